"""The JSON narrowing helpers accept exactly the JSON types they name."""

from __future__ import annotations

import json

import pytest

from dad_ros.util.jsontypes import as_dict, as_float, as_int, as_str


def test_narrowing_accepts_parsed_json() -> None:
    parsed = json.loads('{"a": 1, "b": 2.5, "c": "x", "d": {"e": null}}')
    doc = as_dict(parsed, 'doc')
    assert as_int(doc['a'], 'a') == 1
    assert as_float(doc['a'], 'a') == 1.0
    assert as_float(doc['b'], 'b') == 2.5
    assert as_str(doc['c'], 'c') == 'x'
    assert as_dict(doc['d'], 'd') == {'e': None}


@pytest.mark.parametrize(('helper', 'value', 'named'), [
    (as_dict, [1], 'expected a JSON object, got list'),
    (as_float, True, 'expected a number, got bool'),
    (as_float, '1.0', 'expected a number, got str'),
    (as_int, 1.5, 'expected an integer, got float'),
    (as_int, False, 'expected an integer, got bool'),
    (as_str, 3, 'expected a string, got int'),
])
def test_narrowing_refuses_other_types_naming_the_field(helper, value, named) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(TypeError, match=f'^field: {named}$'):
        helper(value, 'field')
