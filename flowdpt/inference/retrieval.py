"""``RetrievalAgent``: Retrieve and Play, REGENT's no-learning baseline (Sridhar et al. 2024): each step, the
action of the prompt transition nearest the observation. Scoring well where the model does not means the model
is not reading a prompt that holds the answer; failing too, that the prompt does not show enough of the task."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..errors import FlowDPTError
from ..training.checkpoint import read_checkpoint_info
from .agent import Agent, nearest_context, square_distances


class RetrievalAgent(Agent):
    """Nearest-neighbour actions from the context, with a checkpoint's task metadata (statistics, anchors)."""

    def __init__(self, config: dict, metadata: dict[str, dict], seed: int = 0):
        super().__init__(None, config, metadata, torch.device("cpu"), seed=seed, prompt_select="last")  # no model reads

    @classmethod
    def load(cls, ckpt_dir: str | Path, device: str = "auto", seed: int = 0, steps: int | None = None,
             retrieval_lambda: float = 0.0, prompt_select: str = "auto") -> "RetrievalAgent":
        """The checkpoint's metadata and context length only; ``device``, ``steps`` and ``prompt_select`` do
        not apply (it searches the whole prompt, with no model), and a ``retrieval_lambda`` is refused."""
        if retrieval_lambda:
            raise FlowDPTError(f"the retrieval policy plays the nearest prompt state's action alone; "
                               f"retrieval_lambda={retrieval_lambda:g} mixes it into a model's, use the model policy")
        config, metadata, _ = read_checkpoint_info(ckpt_dir)
        return cls(config, metadata, seed=seed)

    def _decide(self, rows: np.ndarray, qn: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        """The action of the nearest prompt observation (Euclidean, normalised) for each active row."""
        empty = sorted({self.row_tasks[i] for i in rows if self.pool_len[i] == 0})
        if empty:
            raise FlowDPTError(f"the retrieval agent has no context to retrieve from for task(s) "
                               f"{', '.join(map(repr, empty))}: give it a prompt (offline evaluation)")
        j, _, _ = nearest_context(square_distances(self.pool_obs[rows], self.pool_len[rows], qn[rows]))
        return self.pool_act[rows, j]
