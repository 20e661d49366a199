"""Closed-loop replays: a registered model drives the follower behind a logged leader
(docs/simulation.md)."""
