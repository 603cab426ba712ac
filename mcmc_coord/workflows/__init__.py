"""Workflows: the layer that reads a ``RunConfig`` and turns it into the small typed values the
layers below take (trial files, prepare spec, EMG input, solver conditions, sampler), then runs one
job (run, cohort, calibrate, modes, diagnose). With ``config``, ``api`` and ``cli`` these are the
only modules that see the configuration.
"""
