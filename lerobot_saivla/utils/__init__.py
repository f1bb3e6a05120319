"""Generic helpers every layer may use: atomic writes (`io`), the dataset files this package reads and writes
(`dataset`), input checks with clear messages (`validation`)."""
