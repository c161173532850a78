"""XYZ / TXT / CSV: comments, headers in any column order, colours and intensity, headerless extras."""

from __future__ import annotations

import numpy as np

from cpd_viewer import io as cio


def test_text_formats(tmp_path):
    (tmp_path / "a.xyz").write_text("# comment\n1 2 3\n\n4 5 6  # trailing comment\n7\t8\t9\n")
    s = cio.load_scan(tmp_path / "a.xyz", units="mm")
    np.testing.assert_array_equal(s.points, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    assert s.format == "xyz" and s.colors is None

    (tmp_path / "b.csv").write_text("X,Y,Z,R,G,B,Intensity\n1,2,3,255,0,10,0.5\n4,5,6,0,128,255,0.25\n")
    s = cio.load_scan(tmp_path / "b.csv", units="mm")
    np.testing.assert_array_equal(s.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(s.colors, [[255, 0, 10], [0, 128, 255]])
    np.testing.assert_array_equal(s.intensity, np.float32([0.5, 0.25]))

    (tmp_path / "c.txt").write_text("intensity y x z\n9 0.1 0.2 0.3\n8 0.4 0.5 nan\n")  # any column order
    s = cio.load_scan(tmp_path / "c.txt")
    assert (s.n_input, s.n_nonfinite, s.units_in_file) == (2, 1, "m")
    np.testing.assert_allclose(s.points, [[200, 100, 300]])
    np.testing.assert_array_equal(s.intensity, [9])

    (tmp_path / "d.txt").write_text("1 2 3 0.1 0.2 0.3\n4 5 6 0.1 0.2 0.3\n")  # headerless: x y z + unknown
    s = cio.load_scan(tmp_path / "d.txt", units="mm")
    assert s.meta["ignored_columns"] == 3 and s.colors is None
