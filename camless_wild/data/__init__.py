"""Data: sources -> downloads -> decoded, filtered frames -> HDF5 shards -> datasets."""
