"""Plots and an HTML report of a session (matplotlib, imported lazily)."""

from .html import write_report

__all__ = ["write_report"]
