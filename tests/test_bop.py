"""BOP results CSV: round trip, units on disk, bad input."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mvpvnet.io.bop import BOPResult, read_bop_results, write_bop_results


def test_round_trip_and_millimetres_on_disk(tmp_path):
    rng = np.random.default_rng(0)
    results = [BOPResult(1, i, 7, float(rng.uniform()), Rotation.random(random_state=rng).as_matrix(),
                         rng.normal(size=3) * 0.1 + [0, 0, 0.6], 0.05 * i) for i in range(4)]
    results.append(BOPResult(2, 0, 3, 1.0, np.eye(3), np.array([0.001, -0.002, 0.5])))
    path = write_bop_results(tmp_path / "mvpvnet_tod-test.csv", results)
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    fields = lines[-1].split(",")
    assert fields[:3] == ["2", "0", "3"] and fields[4].split() == ["1.0", "0.0", "0.0", "0.0", "1.0", "0.0",
                                                                  "0.0", "0.0", "1.0"]
    np.testing.assert_allclose([float(x) for x in fields[5].split()], [1.0, -2.0, 500.0])  # mm
    assert float(fields[6]) == -1.0
    back = read_bop_results(path)
    assert len(back) == len(results)
    for a, b in zip(results, back):
        assert (a.scene_id, a.im_id, a.obj_id) == (b.scene_id, b.im_id, b.obj_id)
        assert a.score == b.score and a.time_s == b.time_s
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_allclose(a.t_m, b.t_m, rtol=1e-15, atol=1e-18)


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match=r"results\[0\]"):
        write_bop_results(tmp_path / "x.csv", [BOPResult(1, 1, 1, 1.0, np.eye(2), np.zeros(3))])
    p = tmp_path / "bad.csv"
    p.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,2,3,0.5,1 0 0 0 1 0 0 0 1,1 2 3,-1\n1,2,3,0.5,1 0 0,1 2 3,-1\n")
    with pytest.raises(ValueError, match=r"bad\.csv:3"):
        read_bop_results(p)
    p.write_text("a,b\n")
    with pytest.raises(ValueError, match="header"):
        read_bop_results(p)
