"""stage_sim: plants with set-valued friction, Moreau time-stepping, encoders, presets."""
