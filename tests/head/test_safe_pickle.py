import os
import pickle
import subprocess

import numpy as np
import pytest
import scipy.sparse as sp

from optimizer.head.safe_pickle import UnsafePickleError, safe_load, to_array


class _RunsCommand:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _Popen:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (subprocess.Popen, (["touch", str(self.marker)],))


@pytest.mark.parametrize("payload", [_RunsCommand, _Popen])
def test_refuses_code_execution_and_runs_nothing(tmp_path, payload):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    # hidden inside an otherwise valid FLAME-like dict
    path.write_bytes(
        pickle.dumps({"v_template": np.zeros((3, 3)), "f": payload(marker)}, protocol=2)
    )
    with pytest.raises(UnsafePickleError, match="allow-list") as info:
        safe_load(path)
    assert str(path) in str(info.value)
    assert not marker.exists()


def test_refuses_builtins_eval(tmp_path):
    path = tmp_path / "eval.pkl"
    # GLOBAL builtins.eval, then REDUCE with a string
    path.write_bytes(b"cbuiltins\neval\n(S'1+1'\ntR.")
    with pytest.raises(UnsafePickleError, match="builtins.eval"):
        safe_load(path)


def test_reconstructor_cannot_build_arbitrary_classes(tmp_path):
    path = tmp_path / "reconstruct.pkl"
    # copy_reg._reconstructor(os._wrap_close, object, None): refused at find_class of os
    path.write_bytes(b"ccopy_reg\n_reconstructor\n(cos\n_wrap_close\nc__builtin__\nobject\nNtR.")
    with pytest.raises(UnsafePickleError, match="os._wrap_close"):
        safe_load(path)


def test_numpy_sparse_and_containers_round_trip(tmp_path):
    data = {
        "a": np.arange(12, dtype=np.float32).reshape(3, 4),
        "b": sp.csc_matrix(np.eye(4)[:3]),
        "c": sp.csr_matrix(np.arange(6.0).reshape(2, 3)),
        "d": sp.coo_matrix(np.array([[0, 2.0], [3.0, 0]])),
        "s": {1, 2},
        "text": "lbs",
    }
    for protocol in (0, 2, 4, 5):
        path = tmp_path / f"p{protocol}.pkl"
        path.write_bytes(pickle.dumps(data, protocol=protocol))
        loaded = safe_load(path)
        np.testing.assert_array_equal(loaded["a"], data["a"])
        for key in "bcd":
            np.testing.assert_array_equal(to_array(loaded[key]), data[key].toarray())
        assert loaded["s"] == {1, 2} and loaded["text"] == "lbs"


def test_truncated_pickle_names_the_file(tmp_path):
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps({"a": np.zeros(1000)}, protocol=4)[:500])
    with pytest.raises(ValueError, match="cut.pkl"):
        safe_load(path)
