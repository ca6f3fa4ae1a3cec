"""Figures and reports of runs and validation stores.

:mod:`cosim.report.figures` draws the figure of ``cosim replay --plot``.
"""
