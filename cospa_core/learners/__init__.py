"""The learning algorithms, one per file: CPC, the predictor, TD3+BC, the behaviour learners (TD3,
SAC), the shared TD3 core, and the loop that trains every seed of one at once.
"""
