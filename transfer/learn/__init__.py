"""The learner: the policy and its encoders, PPO and its terms, the teachers. Imports nothing from jobs/, report/ or runs/."""
