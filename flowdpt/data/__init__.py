"""Datasets: the HDF5 history format, dataset scanning and checks, and the DPT sampler."""
from .catalog import TaskData, scan, summary
from .format import read_history, write_history
from .sampler import DPTBatchSampler, DPTDataset, GroupBatch, collate_groups, iterate_batches

__all__ = ["DPTDataset", "DPTBatchSampler", "GroupBatch", "collate_groups", "iterate_batches", "scan", "summary",
           "TaskData", "read_history", "write_history"]
