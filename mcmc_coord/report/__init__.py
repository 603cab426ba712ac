"""Reports: the HTML pages of a run, a cohort and a diagnosis (figures and tables over the
readers in ``analysis``)."""
