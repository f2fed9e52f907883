"""Offline datasets: one in-memory type, readers for D4RL HDF5 / Minari / npz, a D4RL writer, named datasets."""

from orad.data.dataset import Dataset, from_arrays
from orad.data.registry import dataset_names, load_dataset, orad_home

__all__ = ["Dataset", "dataset_names", "from_arrays", "load_dataset", "orad_home"]
