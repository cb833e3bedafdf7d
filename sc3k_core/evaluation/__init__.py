"""Evaluation: the conditions and their metrics, streams, the trust gate's fit, the gate of a
checkpoint, the generated tables and pictures, and the sc3k-eval command.
"""
