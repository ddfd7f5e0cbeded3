"""Twist about a link: link frames, flow selection, the paper's voting rule, the measured angle."""
