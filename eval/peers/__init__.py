"""The peers run on the same work: robomimic's BC-RNN trained and evaluated,
and its training-cost curve."""
