"""Bag and file I/O on top of the Recording and EstimateLog contracts."""
from graphfuse.io.bag import read_bag, write_bag

__all__ = ["read_bag", "write_bag"]
