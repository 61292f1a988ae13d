"""The TOD object catalogue: one list of names, one symmetry rule, shared by the reader, the generator and
the reports."""
from mvpvnet.data.tod_objects import KEYPOINTS_M, OBJECT_NAMES, REAL_DIAMETER_M, SYMMETRIC, is_symmetric


def test_symmetric_objects():
    assert all(is_symmetric(n) for n in ("ball_0", "bottle_2", "cup_1"))
    assert not any(is_symmetric(n) for n in ("mug_0", "heart_0", "tree_0"))
    assert SYMMETRIC == {"ball_0", "bottle_0", "bottle_1", "bottle_2", "cup_0", "cup_1"}


def test_catalogue_in_the_thesis_order_with_keypoints_and_diameters():
    assert OBJECT_NAMES[:2] == ("ball_0", "bottle_0") and OBJECT_NAMES[-2:] == ("heart_0", "tree_0")
    assert len(OBJECT_NAMES) == len(set(OBJECT_NAMES)) == 15
    assert set(KEYPOINTS_M) == set(REAL_DIAMETER_M) == set(OBJECT_NAMES)
    # the symmetric objects are labelled with their axis ends (the ball with its centre), the others with more
    assert all(len(KEYPOINTS_M[n]) <= 2 for n in SYMMETRIC)
    assert all(len(KEYPOINTS_M[n]) >= 3 for n in OBJECT_NAMES if n not in SYMMETRIC)


def test_bop_object_ids_follow_the_catalogue():
    from mvpvnet.eval.outputs import bop_object_id
    assert [bop_object_id(n) for n in OBJECT_NAMES] == list(range(1, 16))
    assert bop_object_id("my_own_object") == 0
