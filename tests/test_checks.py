"""Tests of dsm_lite._checks, the shared argument checks."""

import numpy as np
import pytest

from dsm_lite._checks import check_int


def test_integers_pass_and_come_back_as_int():
    assert check_int(3, "k") == 3 and type(check_int(np.int64(3), "k", 1, 5)) is int
    assert check_int(0, "refine", 0) == 0 and check_int(-2, "x", high=-1) == -2


@pytest.mark.parametrize("value, low, high, match", [
    (True, None, None, "k must be an integer, got True"),
    (np.bool_(False), 0, None, "k must be an integer >= 0, got "),
    (2.0, 1, None, "k must be an integer >= 1, got 2.0"),
    ("3", 1, 9, r"k must be an integer in \[1, 9\], got '3'"),
    (0, 1, 9, r"k must be an integer in \[1, 9\], got 0"),
    (10, 1, 9, r"k must be an integer in \[1, 9\], got 10"),
    (5, None, 4, "k must be an integer <= 4, got 5"),
])
def test_everything_else_is_refused_with_the_value(value, low, high, match):
    with pytest.raises(ValueError, match=match):
        check_int(value, "k", low, high)


def test_a_renamed_name_raises_an_error_naming_its_replacement():
    from dsm_lite._checks import renamed
    getter = renamed("dsm_lite.example", {"old": "new(path, x)"})
    with pytest.raises(ImportError, match=r"dsm_lite\.example\.old was renamed: use new\(path, x\)"):
        getter("old")
    with pytest.raises(AttributeError, match="has no attribute 'other'"):
        getter("other")


def test_renamed_keywords_are_refused_by_name():
    from dsm_lite._checks import refuse_renamed_keywords
    refuse_renamed_keywords({}, {"faces": "meshes"}, "f()")
    with pytest.raises(TypeError, match="f\\(\\): the keyword 'faces' was renamed 'meshes'"):
        refuse_renamed_keywords({"faces": 1}, {"faces": "meshes"}, "f()")
    with pytest.raises(TypeError, match="unexpected keyword argument 'colour'"):
        refuse_renamed_keywords({"colour": 1}, {"faces": "meshes"}, "f()")


def test_a_function_marked_with_renamed_keywords_names_them_before_binding_its_arguments():
    from dsm_lite._checks import renamed_keywords

    @renamed_keywords(F="faces")
    def area(P, faces):
        return P + faces
    assert area(1, faces=2) == 3 and area.__name__ == "area"
    with pytest.raises(TypeError, match=r"area\(\): the keyword 'F' was renamed 'faces'"):
        area(1, F=2)                                   # faces is missing: the old name is said first
    named = renamed_keywords("Editor", faces="meshes")(lambda meshes: meshes)
    with pytest.raises(TypeError, match="Editor: the keyword 'faces' was renamed 'meshes'"):
        named(faces=1)
