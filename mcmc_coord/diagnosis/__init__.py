"""Sim-to-real gap diagnosis: where the simulation leaves the measurement, which unmodelled
effect explains it, and how far the gap shrinks once that effect is added, on held-out trials.

``measured`` reads and aligns measurements, ``gap`` computes where the gap is, ``effects`` is
the effect library, ``engine`` fits and ranks effects (leave-one-trial-out)."""
