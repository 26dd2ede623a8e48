"""Stage 3, training: losses, the sharded train/eval steps and the loop around them.

Modules, in reading order:
- `losses`: the pose loss (translation + rotation terms) and the correlation flow loss.
- `sharding`: the one `('data',)` mesh; replicated state, batches split on axis 0.
- `step`: `TrainState`, the optimiser, `train_step` / `eval_step` and their jitted forms.
- `distributed`: multi-process start-up (`jax.distributed.initialize`).
- `checkpoint`: orbax checkpoints with a config check and damaged-step fallback.
- `writer`: `metrics.jsonl`, TensorBoard and the progress bar (process 0).
- `loop`: `train_and_evaluate(cfg, workdir)`: resume, train, log, checkpoint, evaluate.
"""
