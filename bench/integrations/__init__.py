"""Front ends of other projects onto the engine: gymnasium ids (`gym_ids`) and `lerobot-eval --env.type=tlcbench`
(`lerobot_env`)."""
