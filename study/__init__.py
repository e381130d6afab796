"""In-process studies: the continuous loop, the sampled loop (single and batch lanes), sweeps,
the one metrics module, plots, and the real-time run's comparison with the sampled loop.

These modules know both sides of the loop (they validate the theorem); the controller's
processes never import them.
"""

__all__: list[str] = []
