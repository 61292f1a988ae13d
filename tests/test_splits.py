"""The thesis's split (Table 4.1, §4.3): leave one texture out, a seeded validation share."""
import pytest

from mvpvnet.data.splits import leave_one_texture_out
from mvpvnet.data.tod import TODDataset


def test_leave_one_texture_out(tiny_root):
    ds = TODDataset(tiny_root, "mug_0")
    for tex in ds.textures:
        sp = leave_one_texture_out(ds, tex, val_fraction=0.25, seed=3)
        assert set(sp.train).isdisjoint(sp.val) and set(sp.train).isdisjoint(sp.test)
        assert set(sp.val).isdisjoint(sp.test)
        assert sorted(sp.train + sp.val + sp.test) == list(range(len(ds)))
        assert all(ds.entries[i][0] == tex for i in sp.test)
        assert all(ds.entries[i][0] != tex for i in sp.train + sp.val)
        assert len(sp.val) == round(0.25 * (len(ds) - len(sp.test)))
        assert sp == leave_one_texture_out(ds, tex, val_fraction=0.25, seed=3)
    textures = [t for t in range(10) for _ in range(20)]
    sp = leave_one_texture_out(textures, 4)
    assert len(sp.test) == 20 and len(sp.val) == 27 and len(sp.train) == 153
    assert leave_one_texture_out(textures, 4, seed=1).val != sp.val
    with pytest.raises(ValueError, match="test_texture"):
        leave_one_texture_out(ds, 9)
    with pytest.raises(ValueError, match="val_fraction"):
        leave_one_texture_out(textures, 4, val_fraction=1.0)
