"""MATLAB .mat files of both kinds the InLoc release uses: v5 (scipy.io) and v7.3 (HDF5, h5py).

scipy reads v4-v7 but refuses v7.3, which MATLAB needs for variables over 2 GB (scans of tens of millions
of points). A v7.3 file is an HDF5 file (after a 512-byte text header) whose top-level datasets are the
variables, each with a ``MATLAB_class`` attribute. MATLAB is column-major and HDF5 row-major, so every
array is stored with its dimensions reversed: a MATLAB N x 1 column is an HDF5 (1, N) dataset and an
H x W x 3 image a (3, W, H) one; we transpose on reading. A cell array is a dataset of HDF5 object
references (same reversed shape), each pointing at the element's dataset under the ``#refs#`` group;
an empty array is stored as its dimensions with ``MATLAB_empty = 1``. No library reads these for us
(scipy: v5 only; hdf5storage / mat73 are not dependencies and do the same few lines), hence this module.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.io
import scipy.io.matlab

from ..errors import InLocError

_NUMERIC = {
    "double": np.float64,
    "single": np.float32,
    "int8": np.int8,
    "uint8": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "logical": np.bool_,
}


def mat_version(path: Path) -> str:
    """ "v5" (v4-v7: scipy) or "v7.3" (HDF5); InLocError naming the file when it is neither."""
    path = Path(path)
    if not path.is_file():
        raise InLocError("file not found", path)
    try:
        major, _ = scipy.io.matlab.matfile_version(str(path))
    except Exception as e:  # scipy raises several types on a non-MAT file
        raise InLocError(f"not a MATLAB .mat file ({e})", path) from None
    return "v7.3" if major == 2 else "v5"


def load_mat(path: str | Path, variables: list[str] | None = None) -> dict[str, object]:
    """The named variables (all when None) of a v5 or v7.3 .mat file as numpy arrays in MATLAB's shape.
    Cell arrays come back as object arrays of numpy arrays, as ``scipy.io.loadmat`` returns them."""
    path = Path(path)
    if mat_version(path) == "v5":
        try:
            return scipy.io.loadmat(str(path), variable_names=variables)
        except Exception as e:
            raise InLocError(f"cannot read .mat file ({e})", path) from None
    import h5py

    try:
        with h5py.File(path, "r") as f:
            names = (
                [n for n in f.keys() if not n.startswith("#")]
                if variables is None
                else [n for n in variables if n in f]
            )
            return {n: _h5_value(f, f[n], path) for n in names}
    except InLocError:
        raise
    except Exception as e:  # h5py: OSError / KeyError / TypeError on a damaged file
        raise InLocError(f"cannot read MATLAB v7.3 (HDF5) file ({e})", path) from None


def _h5_value(f, ds, path: Path):
    import h5py

    if not isinstance(ds, h5py.Dataset):
        raise InLocError(f"{ds.name}: MATLAB structs are not supported here (expected an array or a cell)", path)
    cls = ds.attrs.get("MATLAB_class", b"double")
    cls = cls.decode() if isinstance(cls, bytes) else str(cls)
    if ds.attrs.get("MATLAB_empty", 0):
        return np.zeros(tuple(int(v) for v in np.ravel(ds[()]))[::-1] or (0,), _NUMERIC.get(cls, np.float64))
    if cls == "cell":
        refs = ds[()]
        out = np.empty(refs.shape[::-1], dtype=object)
        for idx in np.ndindex(refs.shape):
            out[idx[::-1]] = _h5_value(f, f[refs[idx]], path)
        return out
    if cls == "char":
        return "".join(map(chr, np.ravel(ds[()].T, order="F")))
    if cls not in _NUMERIC:
        raise InLocError(f"{ds.name}: unsupported MATLAB class {cls!r}", path)
    return np.asarray(ds[()], _NUMERIC[cls]).T


def mat_variables(path: str | Path) -> list[str]:
    """Names of the variables of a v5 or v7.3 .mat file (nothing is loaded)."""
    path = Path(path)
    try:
        if mat_version(path) == "v5":
            return [w[0] for w in scipy.io.whosmat(str(path))]
        import h5py

        with h5py.File(path, "r") as f:
            return [n for n in f.keys() if not n.startswith("#")]
    except InLocError:
        raise
    except Exception as e:
        raise InLocError(f"cannot read .mat file ({e})", path) from None


def load_cell(path: str | Path, name: str, elements: list[int] | None = None) -> list[np.ndarray]:
    """Elements (0-based, MATLAB linear order; all when None) of the cell array ``name``, each flattened
    to 1-D in MATLAB order. A v7.3 file reads only the elements asked for (a scan's intensity column,
    a tenth of its bytes, is never read)."""
    path = Path(path)
    if mat_version(path) == "v5":
        cell = load_mat(path, [name]).get(name)
        if cell is None:
            raise InLocError(f"no variable {name!r}", path)
        items = _cell_items(cell, path, name)
        picked = items if elements is None else [items[i] for i in elements if i < len(items)]
    else:
        import h5py

        try:
            with h5py.File(path, "r") as f:
                if name not in f:
                    raise InLocError(f"no variable {name!r}", path)
                ds = f[name]
                cls = ds.attrs.get("MATLAB_class", b"")
                if (cls.decode() if isinstance(cls, bytes) else str(cls)) != "cell":
                    raise InLocError(f"variable {name!r} is not a cell array (MATLAB_class {cls!r})", path)
                refs = ds[()].T.ravel(order="F")  # MATLAB linear order
                idx = range(len(refs)) if elements is None else [i for i in elements if i < len(refs)]
                picked = [np.asarray(_h5_value(f, f[refs[i]], path)) for i in idx]
        except InLocError:
            raise
        except Exception as e:
            raise InLocError(f"cannot read MATLAB v7.3 (HDF5) file ({e})", path) from None
    n_want = None if elements is None else len(elements)
    if n_want is not None and len(picked) != n_want:
        raise InLocError(f"cell array {name!r} has fewer elements than the {max(elements) + 1} needed", path)
    return [np.asarray(v).ravel(order="F") for v in picked]


def _cell_items(cell, path: Path, name: str) -> list:
    a = np.asarray(cell)
    if a.dtype != object:
        raise InLocError(f"variable {name!r} is not a cell array (got {a.dtype} {a.shape})", path)
    return list(a.ravel(order="F"))
