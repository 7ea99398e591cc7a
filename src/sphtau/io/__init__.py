"""Input/output: PHANTOM dumps (via sarracen) and sphtau's HDF5 results file (via h5py)."""
from .hdf5 import file_sha256, flatten_attrs, read_result, write_result
from .phantom import (DEAD_TAU_FILL, DEFAULT_MU, SHADOW_TAU_FILL, Snapshot, gas_temperature, is_sarracen_frame,
                      read_phantom, snapshot_from_frames, write_phantom_with_tau)

__all__ = ["Snapshot", "read_phantom", "write_phantom_with_tau", "gas_temperature", "DEFAULT_MU", "DEAD_TAU_FILL", "SHADOW_TAU_FILL",
           "snapshot_from_frames", "is_sarracen_frame", "write_result", "read_result", "file_sha256", "flatten_attrs"]
