"""The loop-level sections, which belong to no component: ``[run]`` (how the loop is run:
:class:`diffctrl.core.LoopConfig`), ``[noise]`` (position-measurement noise) and ``[task]``
(the output constraint the metrics judge).  Declared once, next to LoopConfig, in
:mod:`diffctrl.loopconfig`; the config layer reads them here."""
from __future__ import annotations

from diffctrl.loopconfig import NOISE, REFERENCE_TIMES, RUN, TASK

__all__ = ["NOISE", "REFERENCE_TIMES", "RUN", "TASK"]
