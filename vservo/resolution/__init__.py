"""Cartesian → joint redundancy resolution: the resolvers, the T-S fuzzy critic and its SNAC training, their
compiled kernels and evaluation."""
