"""COSPA's learning code: tasks, deployments, CPC, predictor, TD3 and TD3+BC. Imports no ROS."""

__version__ = '0.1.0'
