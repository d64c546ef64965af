"""Environments: the seed's GridWorld and the allow-list of Gymnasium ids jobs may use."""
