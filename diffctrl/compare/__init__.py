"""The comparison behind ``diffctrl compare``: the proposed controller against the baselines on
one case (the paper's Table 3 and Figures 7-8 by default).

* :mod:`diffctrl.compare.run`: the compare config (one ``[compare.<name>]`` table per method),
  cached runs, the plain table, :func:`compare`; its names are this package's API, re-exported
  here (``from diffctrl.compare import compare, CompareMethod``).
* :mod:`diffctrl.compare.tuned`: ``diffctrl compare --tuned`` (every method tuned by the same
  tuner first; it uses this package's API); imported on its own (``from diffctrl.compare import
  tuned``), as it loads the tuner.
* :mod:`diffctrl.compare.table`: the tuned comparison's tables.
"""
from __future__ import annotations

from diffctrl.compare.run import (COLUMNS, DEFAULT_CONFIG, METHOD_KEYS, METHOD_SECTIONS, PAPER_HORIZON,
                                  PAPER_STEADY_START, REMEDY, RUNS, SECTION, TUNE_TABLE, CompareMethod, Report, compare,
                                  csv_text, default_config_path, fingerprint, identity, load_methods, load_run,
                                  markdown, method_raw, open_folder, run_methods, short_run_warning, table_rows)

__all__ = ["COLUMNS", "DEFAULT_CONFIG", "METHOD_KEYS", "METHOD_SECTIONS", "PAPER_HORIZON", "PAPER_STEADY_START",
           "REMEDY", "RUNS", "SECTION", "TUNE_TABLE", "CompareMethod", "Report", "compare", "csv_text",
           "default_config_path", "fingerprint", "identity", "load_methods", "load_run", "markdown", "method_raw",
           "open_folder", "run_methods", "short_run_warning", "table_rows"]
