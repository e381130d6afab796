"""dstr: a direct self-tuning regulator run the way an embedded controller is run.

The composition root: the typed config, the CLI and its commands, the launcher, the process
entry points and their endpoints. The law is in ``controller``, the plant in ``plant_sim``, the
wire in ``bus``, the in-process studies in ``study`` and the log tooling in ``recording``.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]
