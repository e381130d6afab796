"""dstr: a direct self-tuning regulator run the way an embedded controller is run.

The composition root: config, CLI, runners, sweeps, analysis and reports.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]
