InvertedDoublePendulum-v5:
  world_model: lnn
  world_model_kwargs: {diagonal_shift: 3.0}
