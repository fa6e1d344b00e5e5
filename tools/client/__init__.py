"""The client side as a library: the connection (wire.py), a whole session
(run.py: ``gesturestream client`` and ``run_session``, what tests and benches drive),
recordings, received frames back to arrays and BVH, face CSV takes, the speech and
word files a command reads. Imports no other tools package."""
