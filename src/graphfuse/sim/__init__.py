"""The rover simulator: scenario files in, a Recording (and through io.write_bag a real rosbag2) out."""
from graphfuse.sim.scenario import load_scenario
from graphfuse.sim.simulate import simulate

__all__ = ["load_scenario", "simulate"]
