"""The certificate check: Theorem 1 verified on a trained model's sampled starts."""
