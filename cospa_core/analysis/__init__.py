"""What a run tells: linear probes, statistics, embeddings, seed health, the metrics report and its
HTML page.
"""
