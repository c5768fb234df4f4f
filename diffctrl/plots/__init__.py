"""Figures, one module per job; matplotlib with the Agg backend (files only, no display)."""
import matplotlib

matplotlib.use("Agg")
