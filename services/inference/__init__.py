"""Perception: the paper's three networks (microscope keypoints, B-scan keypoints, ILM/RPE layers), their
training (``train.py``, ``eyesurg train NET``) and the no-I/O engine the inference service calls (``engine.py``).
"""
