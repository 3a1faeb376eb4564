"""The scheme as message-passing mango agents (``edopt agents``): one process per agent or
one event loop, TCP or in-process transport; the result is a :class:`~edopt.run.Trajectory`
of the same layout as the sampled model's.
"""
