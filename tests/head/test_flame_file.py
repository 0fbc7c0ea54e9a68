import pickle

import numpy as np
import pytest

from optimizer.head import HeadFileError, UnsafePickleError, read_head_file
from tests.flame_files import random_flame, write_flame2020, write_flame2023, write_npz

WRITERS = {
    "flame2020.pkl": write_flame2020,
    "flame2023.pkl": write_flame2023,
    "model.npz": write_npz,
}


@pytest.mark.parametrize("name", sorted(WRITERS))
def test_reads_every_format_without_chumpy(tmp_path, name):
    import importlib.util

    assert importlib.util.find_spec("chumpy") is None  # the point: no chumpy installed
    model = random_flame()
    arrays = read_head_file(WRITERS[name](tmp_path / name, model))
    np.testing.assert_array_equal(arrays.v_template, model["v_template"])
    np.testing.assert_array_equal(arrays.faces, model["f"])
    assert arrays.shapedirs.shape[2] == 300 and arrays.exprdirs.shape[2] == 100
    np.testing.assert_array_equal(
        np.concatenate([arrays.shapedirs, arrays.exprdirs], 2), model["shapedirs"]
    )
    np.testing.assert_allclose(arrays.J_regressor, model["J_regressor"])
    assert arrays.parents.tolist() == [-1, 0, 1, 1, 1]
    assert arrays.joint_names == ("root", "neck", "jaw", "left_eye", "right_eye")


def test_standin_is_plain_pickle_with_num_shape(standin_path):
    with open(standin_path, "rb") as fh:
        raw = pickle.load(fh)  # loadable by plain pickle
    arrays = read_head_file(standin_path)
    assert arrays.shapedirs.shape[2] == int(raw["num_shape"])
    assert arrays.exprdirs.shape[2] >= 20
    assert arrays.uv_coords is not None and arrays.uv_faces.shape == arrays.faces.shape


def test_faces_alias_and_num_shape_argument(tmp_path):
    model = random_flame(num_components=30)
    model["faces"] = model.pop("f")
    path = write_npz(tmp_path / "m.npz", model)
    with pytest.raises(HeadFileError, match="cannot tell identity from expression"):
        read_head_file(path)
    arrays = read_head_file(path, num_shape=20)
    assert arrays.exprdirs.shape[2] == 10


@pytest.mark.parametrize(
    "change, key",
    [
        (lambda m: m.update(posedirs=m["posedirs"][:, :, :35]), "posedirs"),
        (lambda m: m.update(weights=m["weights"][:-1]), "weights"),
        (lambda m: m["shapedirs"].__setitem__((3, 1, 7), np.nan), "shapedirs"),
        (lambda m: m["posedirs"].__setitem__((0, 0, 0), np.inf), "posedirs"),
        (lambda m: m.update(f=m["f"] + 10_000), "'f'"),
        (lambda m: m.pop("J_regressor"), "J_regressor"),
        (
            lambda m: m.update(kintree_table=np.array([[0, 2, 0, 1, 1], [0, 1, 2, 3, 4]])),
            "kintree_table",
        ),
        (lambda m: m.update(weights=m["weights"] * 2), "weights"),
    ],
)
def test_bad_content_names_the_key(tmp_path, change, key):
    model = random_flame()
    change(model)
    path = write_flame2023(tmp_path / "bad.pkl", model)
    with pytest.raises(HeadFileError) as info:
        read_head_file(path)
    assert key in str(info.value) and "bad.pkl" in str(info.value)


def test_missing_truncated_and_wrong_files(tmp_path):
    with pytest.raises(HeadFileError, match="no such file.*flame.is.tue.mpg.de"):
        read_head_file(tmp_path / "nope.pkl")
    good = write_flame2023(tmp_path / "good.pkl", random_flame())
    cut = tmp_path / "cut.pkl"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(HeadFileError, match="cut.pkl"):
        read_head_file(cut)
    bad_npz = tmp_path / "cut.npz"
    bad_npz.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(HeadFileError, match="cut.npz"):
        read_head_file(bad_npz)
    listing = tmp_path / "list.pkl"
    listing.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(HeadFileError, match="expected a dict"):
        read_head_file(listing)


def test_unsafe_model_file_is_refused(tmp_path):
    import os

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {tmp_path / 'ran'}",))

    model = random_flame()
    model["bs_style"] = Evil()
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps(model))
    with pytest.raises(UnsafePickleError, match="evil.pkl.*posix.system|evil.pkl.*os.system"):
        read_head_file(path)
    assert not (tmp_path / "ran").exists()


def test_expression_names_are_read_where_the_file_gives_them(tmp_path):
    import numpy as np

    from optimizer.head.flame_file import HeadFileError, read_head_file
    from optimizer.head.standin import EXPRESSION_NAMES, build_standin_head, write_standin_head

    arrays = read_head_file(write_standin_head(tmp_path / "head.pkl"))
    assert arrays.expression_names == EXPRESSION_NAMES
    import pickle

    data = build_standin_head()
    data["expression_names"] = np.array(["smile"] * 3)  # 3 names for 24 components
    (tmp_path / "bad.pkl").write_bytes(pickle.dumps(data, protocol=4))
    with pytest.raises(HeadFileError, match="'expression_names' must hold one name"):
        read_head_file(tmp_path / "bad.pkl")
    del data["expression_names"]
    (tmp_path / "plain.pkl").write_bytes(pickle.dumps(data, protocol=4))
    assert read_head_file(tmp_path / "plain.pkl").expression_names is None
