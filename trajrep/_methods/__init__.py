"""Solvers of the tracking problem besides the paper's θ-flow."""
