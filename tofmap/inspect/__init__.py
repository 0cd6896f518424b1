"""Looking at results: a run folder as one object (``load_run``), its plots, the HTML
report and comparisons of runs."""
