"""Simulator nodes that stand in for the robot: they publish the contract's topics."""
