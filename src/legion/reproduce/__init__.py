"""The paper's experiments, each one command: ``legion reproduce NAME --scale cpu|paper``.

A recipe is a sweep (:mod:`legion.sweep`) plus the tables built from its gathered summaries
(:mod:`legion.reproduce.experiments`, :mod:`legion.reproduce.build`).
"""
