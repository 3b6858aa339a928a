"""The lab: evaluation, training and the benchmarks behind `clearfield bench`."""
