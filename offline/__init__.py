"""Everything Skyhand does away from a flight: datasets, training, evaluation, recording and the compared methods.

A running service never imports this package (tests/test_layering.py holds it): the vision worker runs the exported
ONNX models with onnxruntime, and torch, the training extra, is imported here only.
"""
