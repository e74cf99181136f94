InvertedPendulum-v5:
  world_model: achgn_coords
  world_model_kwargs: {metric_floor: 0.01}
InvertedDoublePendulum-v5:
  world_model: achgn_coords
  world_model_kwargs: {metric_floor: 0.01}
Reacher-v5:
  world_model: achgn_coords
  world_model_kwargs: {metric_floor: 0.01}
