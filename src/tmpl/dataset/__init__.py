"""Datasets in the BOP format: layout I/O (:mod:`.bop`), pose errors and recalls (:mod:`.metrics`),
evaluation of a results file (:mod:`.evaluate`), detection over a dataset (:mod:`.run`) and export of
a template database as a BOP split (:mod:`.export`).

Millimetres exist only in the files; everything these modules return is in metres.
"""
