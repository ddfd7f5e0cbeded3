"""The report page (plots, the interactive 3D view) and the overlay video of a session."""

from .html import write_report
from .overlay import write_overlay

__all__ = ["write_overlay", "write_report"]
