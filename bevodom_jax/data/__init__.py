"""Stage 1, data: TFRecord frames -> batches of image pairs with their relative poses.

Modules, in reading order:
- `example_spec`: the record layout (features, shard names) and the dataset manifest reader; no
  TensorFlow. The dataset itself is built by `python -m data_prep.kitti`.
- `input_pipeline`: tf.data (TensorFlow imported lazily): training pairs drawn by the authors'
  rule, ordered evaluation pairs, the ground truth of a sequence.
"""
