# achgn_mech with a bounded factor A (M(q)^-1 entries at most n b^2 + epsilon) on the acro3bot.
acro3bot: {world_model: achgn_mech, world_model_kwargs: {metric_bound: 1.0, metric_floor: 0.01}}
