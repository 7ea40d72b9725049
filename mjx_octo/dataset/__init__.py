"""Demo dataset: on-disk format, atomic writer, validating memory-mapped loader, statistics."""

from mjx_octo.dataset.format import FORMAT_NAME, FORMAT_VERSION, DatasetError
from mjx_octo.dataset.reader import Dataset, load_dataset
from mjx_octo.dataset.stats import array_stats
from mjx_octo.dataset.writer import DatasetWriter, write_dataset

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "Dataset", "DatasetError", "DatasetWriter",
           "array_stats", "load_dataset", "write_dataset"]
