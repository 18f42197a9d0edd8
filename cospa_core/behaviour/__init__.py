"""The behaviour policies that record datasets: TD3 on the point masses, SAC or TD3 on the legged
robots, and the Barkour trotting gait.
"""
