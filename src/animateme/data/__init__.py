"""animateme.data: synthetic 4D faces, CoMA-layout reading, preprocessing.

``EXPRESSIONS`` lists the 12 CoMA expressions in CoMA order.
"""
from .synthetic_expressions import EXPRESSIONS

__all__ = ["EXPRESSIONS"]
