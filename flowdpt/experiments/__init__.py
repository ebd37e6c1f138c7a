"""The experiments above the library, each a resumable collect -> train -> evaluate -> report run under one
stage runner (``stages``): ``demo``, the head and AD ablations (``ablate``) and the reproduction of a recipe
(``reproduce``, with its ``recipe`` and ``dry_run``)."""
