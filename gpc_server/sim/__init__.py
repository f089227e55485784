"""The fleet simulator, registered as the dataset `sim`."""

from gpc_server.sim.simulate import simulate

__all__ = ["simulate"]
