"""Bench recordings: reading every supported format (CSV, dSPACE MAT, ASAM MDF) through one
validating constructor, channel maps, writing the CSV format, synthetic recordings from the
level-one model, and parameter files (a fit result or a plain mapping of values)."""

from ._arrays import Recording as Recording
from ._arrays import recording_from_arrays as recording_from_arrays
from ._arrays import split_cycles as split_cycles
from ._channels import ChannelMap as ChannelMap
from ._channels import read_channel_map as read_channel_map
from ._csv import KNOWN_COLUMNS as KNOWN_COLUMNS
from ._csv import read_bench_csv as read_bench_csv
from ._csv import write_bench_csv as write_bench_csv
from ._load import read_recording as read_recording
from ._paramfile import load_params_file as load_params_file
from ._paramfile import params_file_preset as params_file_preset
from ._paramfile import read_params_values as read_params_values
from ._synth import synthesize as synthesize
