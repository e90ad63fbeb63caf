"""PPO core: pure GAE and loss functions, the rollout buffer and minibatch sampling."""
