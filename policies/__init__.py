"""Policies that run outside patchmon's process, behind the one policy interface
(:class:`patchmon.policy.ChunkPolicy`).

- :mod:`policies.lerobot`: a client of LeRobot's async-inference gRPC service
  (:class:`~policies.lerobot.RemotePolicy`), and ``patchmon policy serve``'s server that answers
  the same protocol with the simulated cell's scripted policies
  (:mod:`policies.lerobot.sim_server`).

This layer may import the core (``patchmon``), the drivers and itself; the backend wires it in.
"""
