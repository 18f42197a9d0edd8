"""What runs on the robot: the checkpoint format and the deployed policy the policy node loads.
Imports no learner, optimiser or baseline.
"""
