"""A table written back into the NWB file it was computed from (the optional extra, like
app/ingest/nwb.py): the file as uploaded, with a processing module holding the table as a
DynamicTable, one column per table column. Everything else of the file is copied as it was
(pynwb's export, its data copied rather than linked: the result stands alone).

    nwb_with_table(upload, "irc_beliefs", "beliefs", "…", columns, descriptions)  → NWB bytes
"""

from __future__ import annotations

import io
import warnings
from typing import Mapping

import numpy as np


def nwb_with_table(
    content: bytes,
    module: str,
    name: str,
    description: str,
    columns: Mapping[str, np.ndarray],
    descriptions: Mapping[str, str],
) -> bytes:
    """The NWB file `content` with a processing module `module` holding the DynamicTable `name` of
    `columns` (each described by `descriptions`, else by its name). ValueError when the file
    already has a module of that name: a table is added once, to the file as uploaded."""
    import h5py
    from hdmf.common import DynamicTable, VectorData  # type: ignore[import-untyped]  # no py.typed
    from pynwb import NWBHDF5IO

    out = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pynwb warns about cached namespaces and the like
        with h5py.File(io.BytesIO(content), "r") as h5, NWBHDF5IO(file=h5, mode="r", load_namespaces=True) as src:
            nwb = src.read()
            if module in nwb.processing:
                raise ValueError(f"the NWB file has a processing module {module!r} already")
            data = [
                VectorData(name=column, description=descriptions.get(column, column), data=_cells(values))
                for column, values in columns.items()
            ]
            nwb.create_processing_module(module, description).add(
                DynamicTable(name=name, description=description, columns=data)
            )
            with h5py.File(out, "w") as h5_out, NWBHDF5IO(file=h5_out, mode="w") as dst:
                dst.export(src_io=src, nwbfile=nwb, write_args={"link_data": False})
    return out.getvalue()


def _cells(values: np.ndarray) -> np.ndarray | list[str]:
    """A column as HDF5 can store it: numbers as numbers (trial ids held as Python objects too),
    anything else (text ids) as str."""
    values = np.asarray(values)
    if values.dtype.kind == "O":
        values = np.asarray(values.tolist())
    if values.dtype.kind in "biuf":
        return values
    return [str(v) for v in values.tolist()]
