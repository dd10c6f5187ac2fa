"""The LASA benchmark: StableNODE against Deep Stable Dynamics and Euclideanizing
Flows: its metrics, records, reports, and the one-shape demo."""
