"""fieldbus.cia301.image: an object bound to a process image is the same object to Python (its
value read, written, encoded, packed into a PDO, uploaded by SDO, pickled), and leaves the image
the moment that would not be exact (a value that is not an int, a read hook)."""

from __future__ import annotations

import pickle

import pytest

from fieldbus.cia301.image import ImageVariable, ProcessImage
from fieldbus.cia301.od import DataType, Variable
from fieldbus.cia301.pdo_map import MappedObject, PdoMap


def _var(index: int, data_type: DataType = DataType.INTEGER32, value: object = 0) -> Variable:
    v = Variable(index, 0, f"obj {index:04X}", data_type, pdo_mappable=True)
    v.value = value
    return v


def test_a_bound_object_reads_and_writes_its_slot() -> None:
    image = ProcessImage()
    pos = _var(0x6064, value=-5)
    slot = image.bind(pos)
    assert slot == 0 and isinstance(pos, ImageVariable)
    assert pos.value == -5 and type(pos.value) is int and image.values[0] == -5
    image.values[0] = 1234  # what compiled code does
    assert pos.value == 1234 and pos.get() == 1234
    assert pos.read_bytes() == (1234).to_bytes(4, "little")
    pos.write_bytes((-7 & 0xFFFFFFFF).to_bytes(4, "little"))  # an SDO download (CiA 301 7.2.4)
    assert image.values[0] == -7
    pos.set(9)
    assert image.values[0] == 9


def test_a_pdo_packs_and_unpacks_bound_objects_as_plain_ones() -> None:
    """CiA 301 7.4.7.1: the payload of a mapping is the same whether or not its objects are bound."""
    def mapped(bind: bool) -> tuple[bytes, tuple[int, ...]]:
        sw, pos = _var(0x6041, DataType.UNSIGNED16, 0x1237), _var(0x6064, value=-100000)
        if bind:
            image = ProcessImage()
            image.bind(sw), image.bind(pos)
        pdo_map = PdoMap([MappedObject(0x6041, 0, 16, 0, DataType.UNSIGNED16, sw),
                          MappedObject(0x6064, 0, 32, 16, DataType.INTEGER32, pos)])
        return pdo_map.pack(), pdo_map.unpack(pdo_map.pack())

    assert mapped(True) == mapped(False)


def test_what_is_not_exact_stays_out_or_leaves() -> None:
    image = ProcessImage()
    assert image.bind(_var(0x2000, DataType.REAL32, 1.5)) is None  # not an integer type
    assert image.bind(_var(0x2001, DataType.UNSIGNED64, 2**63)) is None  # may not fit an int64
    assert image.bind(_var(0x2002, DataType.INTEGER32, 2.0)) is None  # a float value
    hooked = _var(0x2003)
    hooked.read_hook = lambda var: 5
    assert image.bind(hooked) is None
    window = _var(0x6065, DataType.UNSIGNED32, 100)
    slot = image.bind(window)
    assert slot is not None and image.generation == 0
    window.set(250.0)  # in range, so the dictionary takes it: as a float
    assert type(window) is Variable and window.value == 250.0 and type(window.value) is float
    assert image.generation == 1 and image.slot_of(window) is None
    window.set(300)
    assert image.bind(window) == slot and window.value == 300  # its slot kept
    window.value = True  # a bool is not an int here: out again, holding it
    assert type(window) is Variable and window.value is True
    assert image.bind(window) is None
    live = _var(0x6064, value=1)
    image.bind(live)
    live.read_hook = lambda var: 42
    assert type(live) is Variable and live.get() == 42 and live.value == 1
    assert image.generation == 3


def test_a_bound_object_pickles_with_its_image() -> None:
    image = ProcessImage()
    a, b = _var(0x6064, value=3), _var(0x6041, DataType.UNSIGNED16, 7)
    image.bind(a), image.bind(b)
    a2, b2, image2 = pickle.loads(pickle.dumps((a, b, image)))
    assert (a2.value, b2.value) == (3, 7)
    image2.values[0] = 11
    assert a2.value == 11 and a.value == 3  # the copy's objects share the copy's array


@pytest.mark.parametrize("value", [-(2**31), 2**31 - 1, 0])
def test_the_type_range_round_trips(value: int) -> None:
    image = ProcessImage()
    v = _var(0x607A, value=value)
    image.bind(v)
    assert v.value == value and v.decode(v.encode(v.value)) == value
