"""Supervision: what decides whether the arm moves, apart from how it is delivered.

A session is one trial on a source (the simulated cavity, a user's video, ROS); the
workflow is the surgeon's side of each proposal (open, approved, vetoed, expired,
executing, aborted); the supervisor runs a session's ticks and puts the surgeon's
decisions to its loop, recording each in the store (an approval before it acts, an abort
after the arm has held); the frame feed carries what the dashboard draws. This package
imports no web framework and no viser (tests/test_layers.py): app.web delivers it (routes,
the guard, users, connections, the engine process and the composition root).
"""
