"""Exhaust valve (thesis chapter 4, Sec. 5.4): in-cylinder pressure, predictive lift control."""

from ._linear import peak_displacement as peak_displacement
from ._linear import predict_state as predict_state
