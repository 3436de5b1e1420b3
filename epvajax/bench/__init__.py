"""Bench recordings: the CSV format (read and write), synthetic recordings from the
level-one model, and parameter files (a fit result or a plain mapping of values)."""

from ._csv import KNOWN_COLUMNS as KNOWN_COLUMNS
from ._csv import Recording as Recording
from ._csv import read_bench_csv as read_bench_csv
from ._csv import split_cycles as split_cycles
from ._csv import write_bench_csv as write_bench_csv
from ._load import read_recording as read_recording
from ._paramfile import load_params_file as load_params_file
from ._paramfile import read_params_values as read_params_values
from ._synth import synthesize as synthesize
