"""Behaviour unchanged, shown: a tree's plans, certificates and records compared with
another tree's."""
