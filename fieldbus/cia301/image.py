"""A process image: integer objects of a dictionary held in one int64 array.

A drive's cyclic exchange reads and writes the same few objects every cycle: the RPDO's
controlword and target, the actual values the cycle publishes, the TPDO's statusword and
position. Held as attributes of Python objects, each access costs a lookup; and a compiled
cycle (``drives.cyclic_kernel``) cannot reach them at all. Bound to a :class:`ProcessImage`, an
object's value lives in a slot of one array instead: Python code sees no difference (``value``
reads and writes the slot), and the compiled code reads and writes the array, as firmware
does with its process image.

An object stays in the image only while that is exact: an integer type, an ``int`` value and
no read hook. A value of another type written to it, or a read hook set on it, takes it out
(it becomes a plain :class:`~fieldbus.cia301.od.Variable` again, holding the value) and bumps
:attr:`ProcessImage.generation`, so that compiled code built on the image knows to rebuild.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from fieldbus.cia301.od import DataType, Variable

#: Slots per image: the cyclic objects of a drive and its PDO mappings fit many times over.
CAPACITY = 128


class RebuiltOnUnpickle:
    """Pickles without the attributes named in ``_rebuilt`` and makes them again from the rest
    (``_rebuild``) when unpickled: memoryviews of an array, which do not pickle, and which
    cloudpickle (a campaign's snapshots) would turn into copies of their bytes."""

    _rebuilt: ClassVar[tuple[str, ...]] = ()

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        for name in self._rebuilt:
            del state[name]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._rebuild()

    def _rebuild(self) -> None:
        raise NotImplementedError


class ProcessImage(RebuiltOnUnpickle):
    """Slots of int64, one per bound object (see the module doc)."""

    _rebuilt = ("cells",)

    def __init__(self, capacity: int = CAPACITY) -> None:
        self.values = np.zeros(capacity, dtype=np.int64)
        #: The same memory, item by item as Python ints.
        self.cells: memoryview = self.values.data
        #: (index, subindex) -> slot; a slot, once given, stays the object's (rebinding reuses it).
        self.slots: dict[tuple[int, int], int] = {}
        #: Bumped whenever an object leaves the image.
        self.generation = 0

    def _rebuild(self) -> None:
        self.cells = self.values.data

    def reserve(self, keys: list[tuple[int, int]]) -> None:
        """Give these (index, subindex) keys the next slots, in order (compiled code that names
        its slots by number binds its objects to them)."""
        for key in keys:
            if key not in self.slots:
                self.slots[key] = len(self.slots)

    def bind(self, var: Variable) -> int | None:
        """Hold ``var``'s value in the image; its slot, or None where that would not be exact."""
        if isinstance(var, ImageVariable):
            return var._slot if var._process_image is self else None
        value = var.__dict__.get("value")
        dt = var.data_type
        if var.read_hook is not None or type(value) is not int or not dt.is_integer \
                or dt.struct_format is None or dt is DataType.UNSIGNED64:
            return None  # (an UNSIGNED64 may not fit an int64)
        key = (var.index, var.subindex)
        slot = self.slots.get(key)
        if slot is None:
            if len(self.slots) >= len(self.values):
                return None
            slot = self.slots[key] = len(self.slots)
        lo_hi = dt.range
        if lo_hi is not None and not lo_hi[0] <= value <= lo_hi[1]:
            return None  # (out of its type's range: int64 may not hold it; rare, not worth it)
        self.values[slot] = value
        d = var.__dict__
        del d["value"]
        del d["read_hook"]
        var.__class__ = ImageVariable
        d["_process_image"] = self
        d["_cells"] = self.cells
        d["_slot"] = slot
        return slot

    def slot_of(self, var: Variable) -> int | None:
        """The slot of ``var`` if it is bound to this image."""
        if isinstance(var, ImageVariable) and var._process_image is self:
            return var._slot
        return None

    def release(self, var: ImageVariable, value: Any) -> None:
        """Take ``var`` out of the image holding ``value`` (a plain Variable again)."""
        d = var.__dict__
        var.__class__ = Variable  # type: ignore[assignment]
        del d["_process_image"], d["_cells"], d["_slot"]
        d["value"] = value
        d["read_hook"] = None
        self.generation += 1


class ImageVariable(Variable, RebuiltOnUnpickle):
    """A :class:`Variable` whose value is a slot of a :class:`ProcessImage` (made by ``bind``)."""

    _process_image: ProcessImage
    _cells: memoryview
    _slot: int
    _rebuilt = ("_cells",)

    def _rebuild(self) -> None:
        self.__dict__["_cells"] = self._process_image.cells

    # Through a memoryview of the array: its items are Python ints both ways, at a third of the
    # cost of a numpy item and its conversion (every cyclic object is read or written per cycle).
    @property
    def value(self) -> Any:
        return self._cells[self._slot]

    @value.setter
    def value(self, value: Any) -> None:
        if type(value) is int:
            try:
                self._cells[self._slot] = value
                return
            except ValueError:
                pass  # (beyond an int64)
        self._process_image.release(self, value)

    @property
    def read_hook(self) -> Any:
        return None  # (bound only without one)

    @read_hook.setter
    def read_hook(self, hook: Any) -> None:
        if hook is not None:
            self._process_image.release(self, self.value)
            self.read_hook = hook
