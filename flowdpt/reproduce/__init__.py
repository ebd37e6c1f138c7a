"""The reproduction pipeline: one recipe, collect -> train -> evaluate -> report, resumable."""
from .recipe import Recipe, SuiteBudget, shipped_recipes

__all__ = ["Recipe", "SuiteBudget", "shipped_recipes"]
