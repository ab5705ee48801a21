"""Real recordings: ``miluv`` (MILUV UWB ranges with ground truth, a shipped sample) and
``ulog`` (PX4 ULog flight logs to VIO-like displacements).
"""
