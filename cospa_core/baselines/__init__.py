"""The paper's alternatives to COSPA's code, each on the same TD3+BC: VRNN, BOReL-- and
ContraBAR--, and how the pipeline fits and feeds them.
"""
