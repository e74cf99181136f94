# achgn_coords with a floor of 1e-2 on its inverse mass matrix (the default is 1e-3), on the systems with a cart.
cartpole: {world_model: achgn_coords, world_model_kwargs: {metric_floor: 0.01}}
cart2pole: {world_model: achgn_coords, world_model_kwargs: {metric_floor: 0.01}}
cart3pole: {world_model: achgn_coords, world_model_kwargs: {metric_floor: 0.01}}
