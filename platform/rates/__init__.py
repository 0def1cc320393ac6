"""Statistics of success rates shared by the science and the report (``rates.intervals``); numpy only."""
