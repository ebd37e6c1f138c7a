"""flowdpt: a Decision Pretrained Transformer with a flow-matching action head (Vintix II)."""
__version__ = "0.1.0"


def __getattr__(name):  # keep `import flowdpt` light: torch loads only when the model side is used
    if name == "Agent":
        from .inference.agent import Agent
        return Agent
    raise AttributeError(f"module 'flowdpt' has no attribute {name!r}")
