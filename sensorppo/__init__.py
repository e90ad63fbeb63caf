"""sensorppo: PPO with sequence-model encoders, robust to sensor failures."""
