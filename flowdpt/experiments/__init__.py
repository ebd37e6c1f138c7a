"""The experiments, each a resumable collect -> train -> evaluate -> report run under one stage runner (``stages``):
``demo``, the ablations (``ablate``) and the reproduction of a recipe (``reproduce``, ``recipe``, ``dry_run``)."""
