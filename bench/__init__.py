"""Benchmarks: each prints figures (ratios to a baseline measured in the same run); `skyherd bench WHAT` runs them."""
