"""Benchmarks: AOT compile and timing of the kernels, the model's stages and the train step.

Modules:
- `benchmark`: the timing helpers, the sections (limits, kernels, stages, inference, train,
  scaling, memory, allocators) and the report; run by `python -m experiments.benchmark`.
"""
