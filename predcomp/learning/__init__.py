"""Learning the MPC's one-step predictive error: estimator inputs and targets, the ELM,
the BP and ridge baselines with the model file, and training with model selection."""
