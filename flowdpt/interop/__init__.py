"""Interoperability with the authors' release (their checkpoint, their dataset, where their domains differ)."""
from .authors import ConversionReport, from_authors, load_authors_state_dict, to_authors
from .differences import DOMAIN_DIFFERENCES, layout_warning

__all__ = ["ConversionReport", "from_authors", "to_authors", "load_authors_state_dict", "DOMAIN_DIFFERENCES",
           "layout_warning"]
