"""The plant simulator: the canonical plant, its exact sampled form, and the plant service."""

from plant_sim.exact import ExactPlant, build_plant_coefficients, plant_step, split_delay
from plant_sim.plant import Plant, PlantError, plant_rhs

__all__ = ["ExactPlant", "build_plant_coefficients", "plant_step", "split_delay", "Plant", "PlantError", "plant_rhs"]
