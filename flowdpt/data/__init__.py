"""Datasets: the HDF5 history format, dataset scanning and checks, the DPT sampler and the AD one."""
from .catalog import TaskData, scan, summary
from .format import read_history, write_history
from .sampler import DPTBatchSampler, DPTDataset, GroupBatch, collate_groups, iterate_batches
from .windows import ADDataset, WindowBatch, collate_windows

__all__ = ["ADDataset", "WindowBatch", "collate_windows", "DPTDataset", "DPTBatchSampler", "GroupBatch",
           "collate_groups", "iterate_batches", "scan", "summary", "TaskData", "read_history", "write_history"]
