"""An emulated EtherCAT slave controller (ESC) with a CiA 301 device behind it.

The ESC is a 64 KiB address space: registers 0x0000..0x0FFF, process-data RAM
from 0x1000. The slave processes each datagram on the fly as the frame passes
(:meth:`EthercatSlave.on_frame`) and increments the working counter by the
rules of ETG.1000.4 (6.x, "working counter"), once per slave that executes it:

* read command (APRD, FPRD, BRD, LRD): +1 if the read succeeded;
* write command (APWR, FPWR, BWR, LWR): +1 if the write succeeded;
* read-write command (APRW, FPRW, BRW, LRW): +1 for the read, +2 for the write, so +3 for both;
  an LRW through an input-only FMMU gives +1, through an output-only FMMU +2;
* ARMW/FRMW: the addressed slave reads (+1), every other slave writes (+1).

Addressing: APxx/ARMW execute in the slave that sees ADP == 0, and every
slave increments ADP (so the master sends ``-position``); FPxx/FRMW execute
where ADP equals the configured station address (0x0010); BRD/BWR/BRW
execute in every slave (BRD ORs the slaves' data) and increment ADP; LRD/LWR/
LRW go through the FMMUs (0x0600 + 16 n) to physical memory.

SyncManagers (0x0800 + 8 n) guard memory: a mailbox SM written by the master
(SM0) accepts a write only while empty and becomes full when its last byte is
written; the slave's mailbox (SM1) can be read only while full and is emptied
when its last byte is read; a failed access leaves the WKC unchanged (that is
how a master polls a mailbox). A process-data SM that the slave's firmware
keeps deactivated (PDI control 0x0807 bit 0) refuses access: the outputs SM
(SM2) is active only in OP, the inputs SM (SM3) in SAFE-OP and OP, so an LRW
to a slave that dropped out of OP comes back with a lower working counter.
Process data is single-buffered here (the ESC's 3-buffer mode exists to keep
PDI and ECAT from tearing a buffer, which cannot happen in a sequential
simulation); FMMUs map whole bytes (logical start/stop bits 0/7).

Behind the ESC sits the application: a :class:`CanopenDevice` (or an OD and
its :class:`SdoServer`). CoE mailbox requests go to that SDO server. The
process image is built, on PRE-OP -> SAFE-OP, from the RxPDO/TxPDO mapping
objects (0x1600../0x1A00..) assigned in 0x1C12/0x1C13 (ETG.1000.6; without
them, every non-empty mapping record of a valid PDO in index order: a CiA 301
device's PDO whose COB-ID 0x1400../0x1800.. sub 1 has bit 31 set does not
exist). Each cycle the "before outputs" hooks run (a CiA 402 drive takes its
SYNC there: it brings its plant up to the instant with the old set-points and
samples), the outputs (SM2) are unpacked into the mapped variables like a
synchronous RPDO, the cycle hooks run, and the inputs (SM3) are packed from the
mapped variables like a TPDO. The cycle is the frame that wrote SM2 (read SM3
on an input-only slave) in SyncManager mode, or SYNC0 in DC mode (0x0981).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace

import can

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.device import CanopenDevice
from fieldbus.cia301.nmt import NmtCommand, NmtState
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, Variable
from fieldbus.cia301.pdo import RPDO_MAPPING, TPDO_MAPPING
from fieldbus.cia301.pdo_map import PdoMap, compile_map
from fieldbus.cia301.sdo_server import SdoServer
from fieldbus.cia301.service import Event, frame
from fieldbus.clock import Clock, Timer
from fieldbus.ethercat.al import AlState, AlStateMachine, AlStatusCode
from fieldbus.ethercat.coe import COE_SDO_MAILBOX_BYTES, CoeServer
from fieldbus.ethercat.dc import DcClock, DcUnit, JitterModel, Sync0Event
from fieldbus.ethercat.frame import _LOGICAL, _READS, _WRITES, Command, Datagram, EthercatFrame
from fieldbus.ethercat.sii import EEP_CONFIG, EEP_END, EepromInterface, describe, encode_sii

ESC_MEMORY_BYTES = 0x10000
#: the little-endian unsigned registers by size
_UNSIGNED = {1: struct.Struct("<B"), 2: struct.Struct("<H"), 4: struct.Struct("<I"), 8: struct.Struct("<Q")}
# the addressing classes of the commands (ETG.1000.4), as sets: every datagram passes them
_AUTO_INCREMENT = frozenset({Command.APRD, Command.APWR, Command.APRW, Command.ARMW})
_CONFIGURED = frozenset({Command.FPRD, Command.FPWR, Command.FPRW, Command.FRMW})
_READ_MULTIPLE_WRITE = frozenset({Command.ARMW, Command.FRMW})
_BROADCAST_READS = frozenset({Command.BRD, Command.BRW})
PROCESS_RAM_START = 0x1000
#: SYNC0 pulses a slave keeps at least (10 s at 1 kHz); it drops the older half beyond twice that
SYNC0_EVENTS_KEPT = 10_000


class Reg:
    """ESC register addresses (ETG.1000.4, "ESC register map"; Beckhoff ESC datasheet section II)."""

    TYPE = 0x0000
    REVISION = 0x0001
    BUILD = 0x0002
    FMMUS_SUPPORTED = 0x0004
    SYNC_MANAGERS_SUPPORTED = 0x0005
    RAM_SIZE = 0x0006
    PORT_DESCRIPTOR = 0x0007
    FEATURES = 0x0008
    STATION_ADDRESS = 0x0010
    STATION_ALIAS = 0x0012
    DL_CONTROL = 0x0100
    DL_STATUS = 0x0110
    AL_CONTROL = 0x0120
    AL_STATUS = 0x0130
    AL_STATUS_CODE = 0x0134
    PDI_CONTROL = 0x0140
    WATCHDOG_DIVIDER = 0x0400
    WATCHDOG_TIME_PROCESS_DATA = 0x0420
    FMMU = 0x0600
    SM = 0x0800
    DC_RECEIVE_TIME_PORT0 = 0x0900
    DC_RECEIVE_TIME_PORT1 = 0x0904
    DC_SYSTEM_TIME = 0x0910
    DC_RECEIVE_TIME_ECAT = 0x0918
    DC_SYSTEM_TIME_OFFSET = 0x0920
    DC_SYSTEM_TIME_DELAY = 0x0928
    DC_SYSTEM_TIME_DIFFERENCE = 0x092C
    DC_CYCLIC_UNIT_CONTROL = 0x0980
    DC_ACTIVATION = 0x0981
    DC_SYNC0_START_TIME = 0x0990
    DC_SYNC_IMPULSE = 0x0982
    DC_SYNC0_CYCLE_TIME = 0x09A0
    DC_SYNC1_CYCLE_TIME = 0x09A4


FMMU_BYTES = 16
SM_BYTES = 8
N_FMMU = 8
N_SM = 8
# SyncManager control byte: bits 0..1 mode (0 buffered, 2 mailbox), bits 2..3 direction (0 ECAT reads, 1 ECAT writes).
SM_MODE_BUFFERED = 0x00
SM_MODE_MAILBOX = 0x02
SM_DIR_READ = 0x00
SM_DIR_WRITE = 0x04
SM_PDI_IRQ = 0x20
SM_STATUS_MAILBOX_FULL = 0x08
#: SM activate (byte 6) bit 1, written by the master; PDI control (byte 7) bit 1, the slave's acknowledge.
SM_REPEAT_REQUEST = 0x02
#: The control bytes a master writes for SM0..SM3 of a CoE slave.
SM_CONTROL_MAILBOX_OUT = SM_MODE_MAILBOX | SM_DIR_WRITE | SM_PDI_IRQ  # 0x26
SM_CONTROL_MAILBOX_IN = SM_MODE_MAILBOX | SM_DIR_READ | SM_PDI_IRQ  # 0x22
SM_CONTROL_OUTPUTS = SM_MODE_BUFFERED | SM_DIR_WRITE | SM_PDI_IRQ | 0x40  # 0x64, with watchdog
SM_CONTROL_INPUTS = SM_MODE_BUFFERED | SM_DIR_READ | SM_PDI_IRQ  # 0x20
FMMU_TYPE_READ = 0x01  # the master reads: inputs
FMMU_TYPE_WRITE = 0x02  # the master writes: outputs
DC_ACTIVATE_CYCLIC = 0x01
DC_ACTIVATE_SYNC0 = 0x02
#: Smallest mailbox that holds one CoE SDO.
MIN_MAILBOX_BYTES = COE_SDO_MAILBOX_BYTES

SM_MAILBOX_OUT, SM_MAILBOX_IN, SM_OUTPUTS, SM_INPUTS = 0, 1, 2, 3

#: ETG.1000.6 objects: sync manager communication type, RxPDO and TxPDO assignment.
SM_COMMUNICATION_TYPE = 0x1C00
RXPDO_ASSIGN = 0x1C12
TXPDO_ASSIGN = 0x1C13

CycleHook = Callable[[int | None, int], None]  # (None: no SYNC counter, now_ns)

# Byte ranges the master may write (everything else in 0x0000..0x0FFF is read-only from ECAT).
_WRITABLE_RANGES = (
    (0x0010, 0x0014), (0x0100, 0x0104), (0x0120, 0x0122), (0x0200, 0x0204), (0x0400, 0x0444),
    (0x0600, 0x0700), (0x0900, 0x0904), (0x0910, 0x0918), (0x0920, 0x0936), (0x0980, 0x0982),
    (0x0990, 0x0998), (0x09A0, 0x09A8),
)


def _writable_mask() -> bytearray:
    mask = bytearray(PROCESS_RAM_START)
    for lo, hi in _WRITABLE_RANGES:
        mask[lo:hi] = b"\x01" * (hi - lo)
    for n in range(N_SM):
        base = Reg.SM + SM_BYTES * n
        mask[base:base + 5] = b"\x01" * 5  # start, length, control
        mask[base + 6] = 1  # activate; status (5) and PDI control (7) belong to the slave
    return mask


_WRITABLE = _writable_mask()


def add_ethercat_objects(od: ObjectDictionary, rx_pdos: list[int] | None = None,
                         tx_pdos: list[int] | None = None) -> None:
    """0x1C00 (SM communication types) and the PDO assignment 0x1C12/0x1C13 (ETG.1000.6, 5.6.7.4).

    ``rx_pdos``/``tx_pdos`` are the mapping indices assigned by default
    (0x1600../0x1A00..); the arrays hold up to 8 entries and are writable, so a
    master may re-assign in PRE-OP.
    """
    rx = list(rx_pdos or [])
    tx = list(tx_pdos or [])
    od.add_record(SM_COMMUNICATION_TYPE, "Sync manager communication type")
    od.add_sub(SM_COMMUNICATION_TYPE, 0, "Number of used sync manager channels", DataType.UNSIGNED8,
               access=AccessType.RO, default=4)
    for sub, value in ((1, 1), (2, 2), (3, 3), (4, 4)):  # mailbox out, mailbox in, outputs, inputs
        od.add_sub(SM_COMMUNICATION_TYPE, sub, f"Communication type SM{sub - 1}", DataType.UNSIGNED8,
                   access=AccessType.RO, default=value)
    for index, name, pdos in ((RXPDO_ASSIGN, "Sync manager 2 PDO assignment", rx),
                              (TXPDO_ASSIGN, "Sync manager 3 PDO assignment", tx)):
        if len(pdos) > 8:
            raise ValueError(f"0x{index:04X}: {len(pdos)} PDOs assigned, at most 8")
        od.add_record(index, name)
        od.add_sub(index, 0, "Number of assigned PDOs", DataType.UNSIGNED8, default=len(pdos))
        for sub in range(1, 9):
            od.add_sub(index, sub, f"PDO mapping index {sub}", DataType.UNSIGNED16,
                       default=pdos[sub - 1] if sub <= len(pdos) else 0)


def assign_valid_pdos(od: ObjectDictionary) -> None:
    """Put a CANopen device behind an ESC: its PDOs valid on CAN become the default PDO assignment.

    ETG.1000.6 5.6.7.4 assigns PDOs to the process-data SyncManagers in 0x1C12/0x1C13; the CiA 301
    COB-IDs (0x1400../0x1800.. sub 1) have no meaning on EtherCAT. So the mapping records of the
    PDOs that are valid (COB-ID bit 31 clear) are assigned, and their COB-IDs are then marked
    invalid: CiA 301 lets a mapping change only while its PDO is invalid, and an EtherCAT master
    re-maps without touching CAN objects (0x1600:00 = 0, the entries, 0x1600:00 = n; in PRE-OP).
    Nothing is done when the device has an assignment already.
    """
    if RXPDO_ASSIGN in od or TXPDO_ASSIGN in od:
        return
    rx = [RPDO_MAPPING + k for k in range(512) if RPDO_MAPPING + k in od
          and int(od[RPDO_MAPPING + k][0].get()) and pdo_valid(od, RPDO_MAPPING + k)]
    tx = [TPDO_MAPPING + k for k in range(512) if TPDO_MAPPING + k in od
          and int(od[TPDO_MAPPING + k][0].get()) and pdo_valid(od, TPDO_MAPPING + k)]
    add_ethercat_objects(od, rx, tx)
    for mapping in (*rx, *tx):
        cob = od[mapping - 0x200][1]
        cob.set(int(cob.get()) | 0x80000000)


def preop_only_object(var: Variable) -> bool:
    """The PDO assignment (0x1C12/0x1C13) and the mapping records (0x1600..0x17FF, 0x1A00..0x1BFF):
    written in PRE-OP only (ETG.1000.6 5.6.7.4)."""
    i = var.index
    return i in (RXPDO_ASSIGN, TXPDO_ASSIGN) or 0x1600 <= i < 0x1800 or 0x1A00 <= i < 0x1C00


def pdo_valid(od: ObjectDictionary, mapping_index: int) -> bool:
    """Whether the PDO of mapping record ``mapping_index`` exists (CiA 301, 7.5.2.35/7.5.2.37: bit 31
    of its COB-ID, 0x1400../0x1800.. sub 1, clear); True when there is no communication record."""
    comm = mapping_index - 0x200  # 0x1600.. -> 0x1400.., 0x1A00.. -> 0x1800..
    if comm not in od or 1 not in od[comm]:
        return True
    return not int(od[comm][1].get()) & 0x80000000


@dataclass(frozen=True)
class _Sm:
    number: int
    start: int
    length: int
    control: int
    enabled: bool
    deactivated: bool
    end: int  # start + length
    # of the control byte, decoded once (every memory access of every frame asks both)
    mailbox: bool = field(init=False)
    ecat_writes: bool = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "mailbox", self.control & 0x03 == SM_MODE_MAILBOX)
        object.__setattr__(self, "ecat_writes", self.control & 0x0C == SM_DIR_WRITE)


@dataclass(frozen=True)
class _Fmmu:
    logical_start: int
    length: int
    physical_start: int
    type: int


def _fmmu_spans(fmmus: list[_Fmmu], lo: int, hi: int) -> Iterator[tuple[_Fmmu, int, int, int]]:
    """The FMMUs a logical datagram on ``lo..hi`` meets: (FMMU, first and end logical address of
    the overlap, its physical address), where the overlap lies inside the ESC's memory."""
    for f in fmmus:
        a = max(lo, f.logical_start)
        b = min(hi, f.logical_start + f.length)
        if a >= b:
            continue
        phys = f.physical_start + (a - f.logical_start)
        if phys + (b - a) > ESC_MEMORY_BYTES:
            continue
        yield f, a, b, phys


#: a logical datagram's accesses, per FMMU it meets: (physical address, first and end byte in the
#: datagram's data, write, write accepted, outputs-written flag, read, read accepted, inputs-read flag)
_LogicalPlan = tuple[tuple[int, int, int, bool, bool, bool, bool, bool, bool], ...]
#: plans a slave keeps (a master's cyclic datagrams are a handful; others clear them)
_PLANS_KEPT = 64


class CycleOffer:
    """The process data of one cycle, offered by the ESC to a compiled cycle of its application
    (``drives.cyclic.EscCompiledSync``, for the drive of a :class:`~fieldbus.ethercat.node_host.SlaveNodeHost`).

    Before its pre-output hooks (the drive's SYNC) the ESC puts the outputs its SM2 buffer holds
    in :attr:`rx` (None when none are new or it is not in OP). A compiled cycle that applies them
    and packs the inputs sets :attr:`taken` and leaves the inputs' bytes in :attr:`tx`; the ESC
    then writes them to its SM3 buffer instead of applying and packing the objects itself. The
    maps are the ESC's, kept here as they are compiled (``_compile_process_image``).
    """

    def __init__(self) -> None:
        self.rx_maps: list[PdoMap] = []
        self.tx_maps: list[PdoMap] = []
        self.rx: bytes | None = None
        self.tx = b""
        self.taken = False


class EthercatSlave:
    """One ESC and its application. Attach it to an :class:`EthercatBus`, which feeds it frames."""

    def __init__(
        self,
        device: CanopenDevice | None = None,
        *,
        od: ObjectDictionary | None = None,
        node_id: int | None = None,
        name: str = "",
        dc: bool = True,
        dc_clock: DcClock | None = None,
        jitter: JitterModel | None = None,
        esc_type: int = 0x11,
        mirror_nmt: bool = True,
        station_alias: int = 0,
        sii: bytes | None = None,
    ) -> None:
        if device is not None:
            self.od = device.od
            sdo = device.sdo
        else:
            if od is None or node_id is None:
                raise ValueError("an EthercatSlave needs a CanopenDevice, or an od and a node_id")
            self.od = od
            sdo = SdoServer(od, node_id)
        self.device = device
        self.name = name or f"slave node {sdo.node_id}"
        self.mem = bytearray(ESC_MEMORY_BYTES)
        self.mem[Reg.TYPE] = esc_type
        self.mem[Reg.REVISION] = 0x02
        self.mem[Reg.FMMUS_SUPPORTED] = N_FMMU
        self.mem[Reg.SYNC_MANAGERS_SUPPORTED] = N_SM
        self.mem[Reg.RAM_SIZE] = (ESC_MEMORY_BYTES - PROCESS_RAM_START) // 1024
        self.mem[Reg.PORT_DESCRIPTOR] = 0x0F  # ports 0 and 1: MII
        struct.pack_into("<H", self.mem, Reg.FEATURES, 0x000C if dc else 0x0000)  # DC, 64-bit DC
        #: The SII EEPROM: by default the image of :func:`~fieldbus.ethercat.sii.describe` of the OD.
        #: A CoE drive keeps its node address there (its rotary switches), so a master can tell the
        #: drives apart whatever their place on the line.
        self.sii = sii if sii is not None else encode_sii(describe(self.od, station_alias=station_alias, dc=dc))
        self.eeprom = EepromInterface(self.sii, self.mem)
        self.eeprom.on_reload = self._load_config_area
        self._load_config_area()
        # ESC reset values: watchdog divider 2498 -> (2498 + 2) x 40 ns = 100 us; process data 1000 x 100 us
        struct.pack_into("<H", self.mem, Reg.WATCHDOG_DIVIDER, 2498)
        struct.pack_into("<H", self.mem, Reg.WATCHDOG_TIME_PROCESS_DATA, 1000)
        #: Follow the AL state with the device's NMT state (OP = OPERATIONAL, else PRE-OPERATIONAL), so a
        #: profile written for CANopen (e.g. CiA 402, which checks NMT) runs unchanged.
        self.mirror_nmt = mirror_nmt and device is not None
        if self.mirror_nmt and device is not None and device.state is NmtState.INITIALISING:
            device.boot(0)  # the boot-up frame has no meaning on EtherCAT
        self._watchdog: Timer | None = None
        self._watchdog_deadline_ns = 0
        self.al = AlStateMachine(self._check_transition)
        self.coe = CoeServer(sdo, write_guard=self._write_guard, preop_only=preop_only_object)
        self.dc: DcUnit | None = DcUnit(dc_clock, jitter) if dc else None
        #: False: powered off or its cable cut; the bus closes the link in front of it.
        self.alive = True
        self.cycle_hooks: list[CycleHook] = []
        self.pre_output_hooks: list[CycleHook] = []
        #: the cycle's process data offered to the application's compiled cycle (:meth:`offer_cycles`)
        self.offer: CycleOffer | None = None
        #: the last SYNC0 pulses, at least :data:`SYNC0_EVENTS_KEPT` of them (a jitter record)
        self.sync0_events: list[Sync0Event] = []
        self.events: list[Event] = []
        self.rx_maps: list[PdoMap] = []
        self.tx_maps: list[PdoMap] = []
        self.output_bytes = 0
        self.input_bytes = 0
        self.cycles = 0
        self._clock: Clock | None = None
        self._sync0_timer: Timer | None = None
        self._sync0_number = 0
        #: 0x0990 and 0x09A0 as they were when SYNC0 was activated (:meth:`_configure_sync0`)
        self._sync0_start = 0
        self._sync0_cycle = 0
        self._sms: list[_Sm] | None = None
        self._enabled_sms: list[_Sm] = []
        self._fmmus: list[_Fmmu] | None = None
        # the logical datagrams' plans (_logical_plan), for these FMMU and SyncManager lists
        self._plans: dict[tuple[Command, int, int], _LogicalPlan | None] = {}
        self._plans_fmmus: list[_Fmmu] | None = None
        self._plans_sms: list[_Sm] | None = None
        self._last_mailbox_in: bytes | None = None
        self._now_ns = 0
        self._reset_frame_flags()
        self._outputs_fresh = False  # an SM2 write not yet taken over by the firmware
        self._sync_al_registers()
        self._apply_state(AlState.INIT)

    # --- wiring -----------------------------------------------------------------
    def attach(self, clock: Clock) -> None:
        """Called by the bus: SYNC0 timers run on its clock."""
        self._clock = clock

    def add_cycle_hook(self, hook: CycleHook, *, before_outputs: bool = False) -> None:
        """``hook(None, now_ns)`` each process-data cycle, after the outputs took effect and before the
        inputs are packed: the EtherCAT counterpart of :meth:`CanopenDevice.add_sync_hook`.

        With ``before_outputs`` the hook runs before the new outputs are applied instead: the place
        of a CANopen device's SYNC, where a drive advances to the instant with the set-points it
        has and samples its actual values, and only then takes over the synchronous RPDO data.
        """
        (self.pre_output_hooks if before_outputs else self.cycle_hooks).append(hook)

    def offer_cycles(self, offer: CycleOffer) -> None:
        """Offer each cycle's outputs to the application through ``offer`` (see :class:`CycleOffer`)."""
        offer.rx_maps, offer.tx_maps = self.rx_maps, self.tx_maps
        self.offer = offer

    @property
    def station_address(self) -> int:
        return self._u(Reg.STATION_ADDRESS, 2)

    @property
    def state(self) -> AlState:
        return self.al.state

    def _load_config_area(self) -> None:
        """Power-on (or an EEPROM reload command): the ESC copies the configuration area of the SII,
        words 0..6, into its registers, only when the checksum (word 7) matches (ETG.1000.6 5.4)."""
        if not self.eeprom.loaded:
            return
        sii = self.eeprom.image
        self.mem[Reg.PDI_CONTROL:Reg.PDI_CONTROL + 2] = sii[0:2]
        self.mem[Reg.STATION_ALIAS:Reg.STATION_ALIAS + 2] = sii[8:10]
        self.mem[Reg.DC_SYNC_IMPULSE:Reg.DC_SYNC_IMPULSE + 2] = sii[4:6]

    def _write_guard(self, var: Variable) -> None:
        """ETG.1000.6 5.6.7.4: the PDO assignment and mapping change in PRE-OP only; in SAFE-OP and
        OP the process image is in use, and a write is refused with 0x08000022."""
        if preop_only_object(var) and self.al.state in (AlState.SAFE_OP, AlState.OP):
            raise SdoAbortError(SdoAbortCode.CANNOT_TRANSFER_DEVICE_STATE,
                                f"{var.ref()} is written in PRE-OP only ({self.name} is in {self.al.state.name})")

    def local_error(self, code: int, state: AlState = AlState.SAFE_OP) -> None:
        """The application reports an error (e.g. a watchdog): fall back with AL status code ``code``."""
        self.al.local_error(code, state)
        self._after_al_change()

    def power_off(self) -> None:
        self.alive = False

    def drain_events(self) -> list[Event]:
        """AL state changes and refused transitions since the last call."""
        out, self.events = self.events, []
        return out

    # --- register helpers ---------------------------------------------------------
    def read_register(self, address: int, size: int) -> int:
        """Test/diagnostic view of a register as the PDI sees it (no SyncManager rules)."""
        self._refresh(address, size, self._now_ns)
        return int.from_bytes(self.mem[address:address + size], "little")

    def _u(self, address: int, size: int) -> int:
        unsigned = _UNSIGNED.get(size)
        if unsigned is not None:  # (no slice copied: the SYNC0 and watchdog registers, every cycle)
            return int(unsigned.unpack_from(self.mem, address)[0])
        return int.from_bytes(self.mem[address:address + size], "little")

    def _sync_al_registers(self) -> None:
        struct.pack_into("<H", self.mem, Reg.AL_STATUS, self.al.status)
        struct.pack_into("<H", self.mem, Reg.AL_STATUS_CODE, self.al.code)

    def _sm_list(self) -> list[_Sm]:
        if self._sms is None:
            sms = []
            for n in range(N_SM):
                base = Reg.SM + SM_BYTES * n
                start, length, control, _status, activate, pdi = struct.unpack_from("<HHBBBB", self.mem, base)
                sms.append(_Sm(n, start, length, control, bool(activate & 1) and length > 0, bool(pdi & 1),
                               start + length))
            self._sms = sms
            self._enabled_sms = [sm for sm in sms if sm.enabled]
        return self._sms

    def _enabled_sm_list(self) -> list[_Sm]:
        """The enabled SyncManagers: every memory access is checked against them."""
        if self._sms is None:
            self._sm_list()
        return self._enabled_sms

    def _fmmu_list(self) -> list[_Fmmu]:
        if self._fmmus is None:
            fmmus = []
            for n in range(N_FMMU):
                base = Reg.FMMU + FMMU_BYTES * n
                log, length, _lsb, _lse, phys, _psb, typ, act = struct.unpack_from("<IHBBHBBB", self.mem, base)
                if act & 1 and length and typ & 0x03:
                    fmmus.append(_Fmmu(log, length, phys, typ & 0x03))
            self._fmmus = fmmus
        return self._fmmus

    def _sm_full(self, n: int) -> bool:
        return bool(self.mem[Reg.SM + SM_BYTES * n + 5] & SM_STATUS_MAILBOX_FULL)

    def _set_sm_full(self, n: int, full: bool) -> None:
        at = Reg.SM + SM_BYTES * n + 5
        if full:
            self.mem[at] |= SM_STATUS_MAILBOX_FULL
        else:
            self.mem[at] &= ~SM_STATUS_MAILBOX_FULL & 0xFF

    def _set_pdi_deactivated(self, n: int, deactivated: bool) -> None:
        at = Reg.SM + SM_BYTES * n + 7
        self.mem[at] = (self.mem[at] & 0xFE) | (1 if deactivated else 0)
        self._sms = None

    # --- frame processing ---------------------------------------------------------
    def _reset_frame_flags(self) -> None:
        self._port1_ns: int | None = None
        self._al_control_written = False
        self._mailbox_received = False
        self._outputs_written = False
        self._inputs_read = False
        self._sync_config_written = False
        self._mailbox_repeat = False

    def on_frame(self, frame: EthercatFrame, port0_ns: int, port1_ns: int | None) -> None:
        """The frame passes: ``port0_ns`` its arrival (bus time, ns) on port 0; ``port1_ns`` its arrival back
        on port 1, or None when port 1 is closed (the last slave). The frame is modified in place."""
        self.pass_frame(frame, port0_ns, port1_ns)
        self._after_frame(self._now_ns)  # (after_frame)

    def pass_frame(self, frame: EthercatFrame, port0_ns: int, port1_ns: int | None) -> None:
        """The ESC's part alone: every datagram read or written as the frame passes. The firmware's
        reaction (:meth:`after_frame`) comes after, once the frame has gone on: a transport on a real
        wire sends the frame back between the two, as an ESC forwards it long before its PDI
        interrupt has been served."""
        self._reset_frame_flags()
        self._now_ns = port0_ns
        self._port1_ns = port1_ns
        # PDI operational (the EEPROM loaded correctly), link on port 0, port 0 communicating
        dl = (0x0001 if self.eeprom.loaded else 0) | 0x0010 | 0x0200
        dl |= (0x0020 | 0x0800) if port1_ns is not None else 0x0400  # port 1 open, or loop closed
        struct.pack_into("<H", self.mem, Reg.DL_STATUS, dl)
        for dg in frame.datagrams:
            self._datagram(dg)

    def after_frame(self) -> None:
        """The firmware's reaction to what the last frame wrote (AL control, mailbox, SYNC config, cycle)."""
        self._after_frame(self._now_ns)

    def _datagram(self, dg: Datagram) -> None:
        cmd = dg.cmd
        if cmd is Command.NOP:
            return
        if cmd in _LOGICAL:
            self._logical(dg)
            return
        address = dg.address  # ADP in the low word (Datagram.adp, inline)
        if cmd in _AUTO_INCREMENT:
            addressed = address & 0xFFFF == 0
            dg.address = (address & 0xFFFF0000) | ((address + 1) & 0xFFFF)
        elif cmd in _CONFIGURED:
            addressed = address & 0xFFFF == self.station_address
        else:  # broadcast
            addressed = True
            dg.address = (address & 0xFFFF0000) | ((address + 1) & 0xFFFF)
        if cmd in _READ_MULTIPLE_WRITE:
            if addressed:
                self._physical(dg, read=True, write=False)
            else:
                self._physical(dg, read=False, write=True)
            return
        if not addressed:
            return
        self._physical(dg, read=cmd in _READS, write=cmd in _WRITES, broadcast=cmd in _BROADCAST_READS)

    def _physical(self, dg: Datagram, *, read: bool, write: bool, broadcast: bool = False) -> None:
        addr, n = dg.ado, len(dg.data)
        if n == 0 or addr + n > ESC_MEMORY_BYTES:
            return
        old = self._read(addr, n) if read else None
        wrote = self._write(addr, bytes(dg.data)) if write else False
        if old is not None:
            if broadcast:
                dg.data[:] = (int.from_bytes(dg.data, "little") | int.from_bytes(old, "little")).to_bytes(n, "little")
            else:
                dg.data[:] = old
            dg.wkc += 1
        if wrote:
            dg.wkc += 2 if read else 1

    def _logical(self, dg: Datagram) -> None:
        lo = dg.address
        data = dg.data
        hi = lo + len(data)
        cmd = dg.cmd
        fmmus, sms = self._fmmu_list(), self._sm_list()
        if fmmus is not self._plans_fmmus or sms is not self._plans_sms:
            self._plans.clear()
            self._plans_fmmus, self._plans_sms = fmmus, sms
        key = (cmd, lo, hi)
        plans = self._plans
        if key in plans:
            plan = plans[key]
        else:
            if len(plans) >= _PLANS_KEPT:
                plans.clear()
            plan = plans[key] = self._logical_plan(cmd, lo, hi, fmmus)
        if plan is not None:
            mem = self.mem
            did_read = did_write = False
            for phys, a, b, write, write_ok, write_flag, read, read_ok, read_flag in plan:
                if write:
                    if write_flag:
                        self._outputs_written = True
                    if write_ok:
                        mem[phys:phys + b - a] = data[a:b]
                        did_write = True
                if read:
                    if read_flag:
                        self._inputs_read = True
                    if read_ok:
                        data[a:b] = mem[phys:phys + b - a]
                        did_read = True
            if did_read:
                dg.wkc += 1
            if did_write:
                dg.wkc += 2 if cmd is Command.LRW else 1
            return
        self._logical_through_fmmus(dg, fmmus)

    def _logical_plan(self, cmd: Command, lo: int, hi: int, fmmus: list[_Fmmu]) -> _LogicalPlan | None:
        """What :meth:`_logical_through_fmmus` does with a datagram of ``cmd`` on ``lo..hi``, worked
        out once for the FMMUs and SyncManagers as they are: the cyclic LRD/LWR/LRW pass every
        slave every cycle (at 16 kHz, a few hundred thousand a second). Only where every access
        lands in process RAM under process-data SyncManagers, whose answer depends on their set-up
        alone; None (the datagram takes the general path) where a mailbox (its full flag) or a
        register (its side effects) is touched."""
        steps: list[tuple[int, int, int, bool, bool, bool, bool, bool, bool]] = []
        writes = cmd is Command.LWR or cmd is Command.LRW
        reads = cmd is Command.LRD or cmd is Command.LRW
        for f, a, b, phys in _fmmu_spans(fmmus, lo, hi):
            end = phys + (b - a)
            if phys < PROCESS_RAM_START:
                return None
            write = bool(f.type & FMMU_TYPE_WRITE) and writes
            read = bool(f.type & FMMU_TYPE_READ) and reads
            met = [sm for sm in self._enabled_sms if sm.end > phys and sm.start < end]
            if any(sm.mailbox for sm in met):
                return None
            write_ok, write_flag, read_ok, read_flag = True, False, True, False
            # _write's and _read's walks over the SyncManagers, in their order (a refusal ends
            # the walk; a flag set before it stays set)
            for sm in met:
                if not sm.ecat_writes or sm.deactivated:
                    write_ok = False
                    break
                write_flag = True
            for sm in met:
                if sm.deactivated:
                    read_ok = False
                    break
                if not sm.ecat_writes:
                    read_flag = True
            steps.append((phys, a - lo, b - lo, write, write_ok, write_flag, read, read_ok, read_flag))
        return tuple(steps)

    def _logical_through_fmmus(self, dg: Datagram, fmmus: list[_Fmmu]) -> None:
        lo = dg.address
        hi = lo + len(dg.data)
        cmd = dg.cmd
        did_read = did_write = False
        for f, a, b, phys in _fmmu_spans(fmmus, lo, hi):
            if f.type & FMMU_TYPE_WRITE and cmd in (Command.LWR, Command.LRW):
                if self._write(phys, bytes(dg.data[a - lo:b - lo])):
                    did_write = True
            if f.type & FMMU_TYPE_READ and cmd in (Command.LRD, Command.LRW):
                got = self._read(phys, b - a)
                if got is not None:
                    dg.data[a - lo:b - lo] = got
                    did_read = True
        if did_read:
            dg.wkc += 1
        if did_write:
            dg.wkc += 2 if cmd is Command.LRW else 1

    # --- memory access under the SyncManager rules ----------------------------------
    def _read(self, addr: int, n: int) -> bytes | None:
        end = addr + n
        emptied: list[int] = []
        for sm in self._enabled_sm_list():
            if sm.end <= addr or sm.start >= end:
                continue
            if sm.mailbox:
                if sm.ecat_writes or sm.deactivated or not self._sm_full(sm.number):
                    return None
                if end >= sm.end:
                    emptied.append(sm.number)
            elif sm.deactivated:
                return None
            elif not sm.ecat_writes:
                self._inputs_read = True
        self._refresh(addr, n, self._now_ns)
        data = bytes(self.mem[addr:end])
        for number in emptied:
            self._set_sm_full(number, False)
        return data

    def _write(self, addr: int, data: bytes) -> bool:
        n = len(data)
        end = addr + n
        filled: list[int] = []
        for sm in self._enabled_sm_list():
            if sm.end <= addr or sm.start >= end:
                continue
            if not sm.ecat_writes:
                return False
            if sm.mailbox:
                if sm.deactivated or self._sm_full(sm.number):
                    return False
                if end >= sm.end:
                    filled.append(sm.number)
            elif sm.deactivated:
                return False
            else:
                self._outputs_written = True
        if addr >= PROCESS_RAM_START:
            self.mem[addr:end] = data
        else:
            self._write_registers(addr, data)
        for number in filled:
            self._set_sm_full(number, True)
            if number == SM_MAILBOX_OUT:
                self._mailbox_received = True
        return True

    def _write_registers(self, addr: int, data: bytes) -> None:
        end = addr + len(data)
        if Reg.DC_SYSTEM_TIME <= addr and end <= Reg.DC_SYSTEM_TIME + 8:
            # the DC drift datagram of every cycle (ARMW/FRMW to 0x0910): the system time is not
            # stored but compensated, and no other register is touched (the general walk below
            # comes to the same, byte by byte)
            if self.dc is not None:
                self._compensate(addr, data)
            return
        for i, byte in enumerate(data):
            at = addr + i
            if at < PROCESS_RAM_START:
                if _WRITABLE[at] and not Reg.DC_SYSTEM_TIME <= at < Reg.DC_SYSTEM_TIME + 8:
                    self.mem[at] = byte
            else:
                self.mem[at] = byte

        def hit(lo: int, size: int) -> bool:
            return addr < lo + size and end > lo

        if hit(EEP_CONFIG, EEP_END - EEP_CONFIG):
            lo = max(addr, EEP_CONFIG)
            self.eeprom.written(lo, data[lo - addr:min(end, EEP_END) - addr], self._now_ns)
        if hit(Reg.AL_CONTROL, 2):
            self._al_control_written = True
        if hit(Reg.FMMU, FMMU_BYTES * N_FMMU):
            self._fmmus = None
        if hit(Reg.SM, SM_BYTES * N_SM):
            self._sms = None
            for sm in self._sm_list():
                if not sm.enabled:
                    self._set_sm_full(sm.number, False)
            sm1 = Reg.SM + SM_BYTES * SM_MAILBOX_IN
            repeat = self.mem[sm1 + 6] & SM_REPEAT_REQUEST
            if addr >= sm1 + 4 and end <= sm1 + 8:  # the master's toggle (not an SM set-up)
                if repeat != self.mem[sm1 + 7] & SM_REPEAT_REQUEST:
                    self._mailbox_repeat = True
            else:  # a new set-up of SM1 starts with the acknowledge where the request is
                self.mem[sm1 + 7] = (self.mem[sm1 + 7] & ~SM_REPEAT_REQUEST & 0xFF) | repeat
        dc = self.dc
        if dc is None:
            return
        if hit(Reg.DC_RECEIVE_TIME_PORT0, 4):
            dc.latch(self._now_ns, self._port1_ns)
        if hit(Reg.DC_SYSTEM_TIME, 8):
            self._compensate(addr, data)
        if hit(Reg.DC_SYSTEM_TIME_OFFSET, 8):
            dc.set_offset(struct.unpack_from("<q", self.mem, Reg.DC_SYSTEM_TIME_OFFSET)[0])
        if hit(Reg.DC_SYSTEM_TIME_DELAY, 4):
            dc.delay_ns = self._u(Reg.DC_SYSTEM_TIME_DELAY, 4)
        if hit(Reg.DC_ACTIVATION, 1) or hit(Reg.DC_SYNC0_START_TIME, 8) or hit(Reg.DC_SYNC0_CYCLE_TIME, 4):
            self._sync_config_written = True

    def _compensate(self, addr: int, data: bytes) -> None:
        assert self.dc is not None
        if addr != Reg.DC_SYSTEM_TIME or len(data) not in (4, 8):
            return
        received = int.from_bytes(data, "little")
        if len(data) == 4:
            # A 32-bit write carries the low half; complete it with our own high half.
            own = self.dc.system_ns(self._now_ns)
            received |= own & ~0xFFFFFFFF
            if received - own > 1 << 31:
                received -= 1 << 32
            elif own - received > 1 << 31:
                received += 1 << 32
        self.dc.compensate(received, self._now_ns)

    def _refresh(self, addr: int, n: int, now_ns: int) -> None:
        if addr < EEP_END and addr + n > EEP_CONFIG:
            self.eeprom.refresh(now_ns)
        dc = self.dc
        if dc is None or addr >= Reg.DC_SYSTEM_TIME_DIFFERENCE + 4 or addr + n <= Reg.DC_RECEIVE_TIME_PORT0:
            return
        m = self.mem
        struct.pack_into("<I", m, Reg.DC_RECEIVE_TIME_PORT0, dc.receive_port0 & 0xFFFFFFFF)
        struct.pack_into("<I", m, Reg.DC_RECEIVE_TIME_PORT1, dc.receive_port1 & 0xFFFFFFFF)
        struct.pack_into("<Q", m, Reg.DC_SYSTEM_TIME, dc.system_ns(now_ns) & 0xFFFFFFFFFFFFFFFF)
        struct.pack_into("<Q", m, Reg.DC_RECEIVE_TIME_ECAT, dc.receive_ecat & 0xFFFFFFFFFFFFFFFF)
        struct.pack_into("<q", m, Reg.DC_SYSTEM_TIME_OFFSET, dc.offset_ns)
        struct.pack_into("<I", m, Reg.DC_SYSTEM_TIME_DELAY, dc.delay_ns & 0xFFFFFFFF)
        diff = dc.difference_ns
        # Sign and magnitude: bit 31 set when our copy was smaller than the received time.
        struct.pack_into("<I", m, Reg.DC_SYSTEM_TIME_DIFFERENCE,
                         (min(abs(diff), 0x7FFFFFFF)) | (0x80000000 if diff < 0 else 0))

    # --- the firmware's reaction, after the frame has passed -----------------------
    def _after_frame(self, now_ns: int) -> None:
        if self._al_control_written:
            self.al.control(self._u(Reg.AL_CONTROL, 2))
            self._after_al_change()
        if self._mailbox_received:
            sm = self._sm_list()[SM_MAILBOX_OUT]
            raw = bytes(self.mem[sm.start:sm.end])
            self._set_sm_full(SM_MAILBOX_OUT, False)  # the firmware has taken the mail
            self.coe.on_mailbox(raw, now_ns, reply_bytes=self._sm_list()[SM_MAILBOX_IN].length)
        if self._mailbox_repeat:
            self._repeat_mailbox()
        # (CoeServer.process has an SDO transfer's timeout to check, and _fill_mailbox_in a
        # mailbox to send, only when they are there: not asked otherwise, as after the two cyclic
        # frames of every cycle, which carry neither)
        coe = self.coe
        if coe.sdo_server.busy:
            coe.process(now_ns)
        if coe.outbox:
            self._fill_mailbox_in()
        if self._sync_config_written:
            self._configure_sync0()
        if self._outputs_written and self.al.state is AlState.OP:
            self._arm_watchdog(now_ns)
            self._outputs_fresh = True
        if self._sync0_timer is None and self.al.state in (AlState.SAFE_OP, AlState.OP):  # (not DC-synchronous)
            triggered = self._outputs_written if self.output_bytes else self._inputs_read
            if triggered:
                self._cycle(now_ns)

    def _fill_mailbox_in(self) -> None:
        if not self.coe.outbox or self.al.state is AlState.INIT:
            return
        sm = self._sm_list()[SM_MAILBOX_IN]
        if not (sm.enabled and sm.mailbox and not sm.ecat_writes) or self._sm_full(SM_MAILBOX_IN):
            return
        mbx = replace(self.coe.outbox.popleft(), address=self.station_address)
        try:
            raw = mbx.encode(sm.length)
        except ValueError:
            return
        self.mem[sm.start:sm.end] = raw
        self._last_mailbox_in = raw
        self._set_sm_full(SM_MAILBOX_IN, True)

    def _repeat_mailbox(self) -> None:
        """ETG.1000.4 mailbox repeat: the master lost our last mailbox (its read failed) and toggled the
        repeat request (SM1 activate bit 1); the last one is put back and the toggle acknowledged in
        SM1's PDI control bit 1."""
        base = Reg.SM + SM_BYTES * SM_MAILBOX_IN
        sm = self._sm_list()[SM_MAILBOX_IN]
        if self._last_mailbox_in is not None and sm.enabled and len(self._last_mailbox_in) == sm.length:
            self.mem[sm.start:sm.end] = self._last_mailbox_in
            self._set_sm_full(SM_MAILBOX_IN, True)
        self.mem[base + 7] = (self.mem[base + 7] & ~SM_REPEAT_REQUEST & 0xFF) | (self.mem[base + 6] & SM_REPEAT_REQUEST)

    def _after_al_change(self) -> None:
        self._sync_al_registers()
        for ev in self.al.drain_events():
            self.events.append(ev)
            new = getattr(ev, "new", None)
            if new is not None:
                self._apply_state(new)

    def _apply_state(self, state: AlState) -> None:
        """What the firmware enables in each state (ETG.1000.6, 6.4.1: services per state)."""
        rank = {AlState.INIT: 0, AlState.BOOT: 0, AlState.PRE_OP: 1, AlState.SAFE_OP: 2, AlState.OP: 3}[state]
        self._set_pdi_deactivated(SM_MAILBOX_OUT, rank < 1)
        self._set_pdi_deactivated(SM_MAILBOX_IN, rank < 1)
        self._set_pdi_deactivated(SM_INPUTS, rank < 2)
        self._set_pdi_deactivated(SM_OUTPUTS, rank < 3)
        if rank == 0:
            self.coe.reset()
            self._set_sm_full(SM_MAILBOX_OUT, False)
            self._set_sm_full(SM_MAILBOX_IN, False)
        if rank >= 2 and state is AlState.SAFE_OP:
            self._pack_inputs()  # the first inputs the master reads are already valid
        if rank < 2:
            self._stop_sync0()
        if state is AlState.OP:
            self._arm_watchdog(self._now_ns)
        elif self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None
        if self.mirror_nmt and self.device is not None:
            cmd = NmtCommand.START if state is AlState.OP else NmtCommand.ENTER_PRE_OPERATIONAL
            self.device.on_frame(frame(0x000, bytes((cmd, self.device.node_id))), self._now_ns)

    # --- SyncManager watchdog ---------------------------------------------------------
    def watchdog_time_ns(self) -> int:
        """Process-data watchdog (0x0420 x (0x0400 + 2) x 40 ns); 0 = off."""
        return self._u(Reg.WATCHDOG_TIME_PROCESS_DATA, 2) * (self._u(Reg.WATCHDOG_DIVIDER, 2) + 2) * 40

    def _arm_watchdog(self, now_ns: int) -> None:
        """(Re)start the SM2 watchdog: outputs not written for its time drop OP to SAFE-OP, 0x001B."""
        wd = self.watchdog_time_ns()
        if wd == 0 or self._clock is None or not self.output_bytes:
            if self._watchdog is not None:
                self._watchdog.cancel()
                self._watchdog = None
            return
        self._watchdog_deadline_ns = now_ns + wd
        # Outputs come every cycle: the pending timer is kept and, when it fires early, moved on to
        # the latest deadline (one timer per watchdog period, not one per cycle).
        if self._watchdog is None or self._watchdog.when_ns > self._watchdog_deadline_ns:
            if self._watchdog is not None:
                self._watchdog.cancel()
            self._watchdog = self._clock.call_at_ns(self._watchdog_deadline_ns, self._watchdog_expired)

    def _watchdog_expired(self) -> None:
        self._watchdog = None
        assert self._clock is not None
        if self._clock.now_ns() < self._watchdog_deadline_ns:
            self._watchdog = self._clock.call_at_ns(self._watchdog_deadline_ns, self._watchdog_expired)
            return
        if self.alive and self.al.state is AlState.OP:
            assert self._clock is not None
            self._now_ns = self._clock.now_ns()
            self.local_error(AlStatusCode.SYNC_MANAGER_WATCHDOG)

    # --- the application's other frames ---------------------------------------------------
    def forward(self, frames: list[can.Message]) -> None:
        """CAN frames the CiA 301 device produced: an EMCY (0x80 + node) becomes a CoE emergency
        (ETG.1000.6, 5.6.4); PDOs, heartbeats and boot-ups have no meaning on EtherCAT and are dropped."""
        node = self.coe.sdo.node_id
        for msg in frames:
            if msg.arbitration_id == 0x80 + node and len(msg.data) == 8:
                self.coe.emergency(bytes(msg.data))
        if self.al.state is not AlState.INIT:
            self._fill_mailbox_in()

    # --- AL transition checks --------------------------------------------------------
    def _check_transition(self, old: AlState, new: AlState) -> int:
        sms = self._sm_list()
        if new is AlState.PRE_OP:
            out, inn = sms[SM_MAILBOX_OUT], sms[SM_MAILBOX_IN]
            ok = (out.enabled and out.mailbox and out.ecat_writes and out.length >= MIN_MAILBOX_BYTES
                  and inn.enabled and inn.mailbox and not inn.ecat_writes and inn.length >= MIN_MAILBOX_BYTES
                  and out.start >= PROCESS_RAM_START and inn.start >= PROCESS_RAM_START
                  and (out.end <= inn.start or inn.end <= out.start))
            return 0 if ok else AlStatusCode.INVALID_MAILBOX_CONFIGURATION_PREOP
        if new is AlState.SAFE_OP:
            try:
                self._compile_process_image()
            except (SdoAbortError, ValueError):
                return AlStatusCode.INVALID_OUTPUT_CONFIGURATION
            outs, ins = sms[SM_OUTPUTS], sms[SM_INPUTS]
            if self.output_bytes and not (outs.enabled and not outs.mailbox and outs.ecat_writes
                                          and outs.length == self.output_bytes):
                return AlStatusCode.INVALID_OUTPUT_CONFIGURATION
            if self.input_bytes and not (ins.enabled and not ins.mailbox and not ins.ecat_writes
                                         and ins.length == self.input_bytes):
                return AlStatusCode.INVALID_INPUT_CONFIGURATION
            act = self.mem[Reg.DC_ACTIVATION]
            if act & DC_ACTIVATE_SYNC0 and (self.dc is None or self._u(Reg.DC_SYNC0_CYCLE_TIME, 4) == 0):
                return AlStatusCode.INVALID_DC_SYNC_CONFIGURATION
        return 0

    # --- process data -----------------------------------------------------------------
    def _assigned(self, assign_index: int, mapping_base: int) -> list[int]:
        od = self.od
        if assign_index in od:
            entry = od[assign_index]
            n = int(entry[0].get())
            return [int(entry[i].get()) for i in range(1, n + 1)]
        return [mapping_base + k for k in range(512) if mapping_base + k in od and int(od[mapping_base + k][0].get())
                and pdo_valid(od, mapping_base + k)]

    def _maps(self, assign_index: int, mapping_base: int, *, rpdo: bool) -> list[PdoMap]:
        maps = []
        for index in self._assigned(assign_index, mapping_base):
            rec = self.od[index]
            n = int(rec[0].get())
            maps.append(compile_map(self.od, [int(rec[i].get()) for i in range(1, n + 1)], rpdo=rpdo))
        return maps

    def _compile_process_image(self) -> None:
        """Read the PDO assignment and mapping (the objects a master may have re-written in PRE-OP)."""
        self.rx_maps = self._maps(RXPDO_ASSIGN, RPDO_MAPPING, rpdo=True)
        self.tx_maps = self._maps(TXPDO_ASSIGN, TPDO_MAPPING, rpdo=False)
        for m in (*self.rx_maps, *self.tx_maps):
            if not m.byte_aligned:
                raise ValueError(f"{self.name}: a PDO of {m.bit_length} bits is not byte-aligned")
        self.output_bytes = sum(m.byte_length for m in self.rx_maps)
        self.input_bytes = sum(m.byte_length for m in self.tx_maps)
        if self.offer is not None:
            self.offer.rx_maps, self.offer.tx_maps = self.rx_maps, self.tx_maps

    def _apply_outputs(self) -> None:
        sm = self._sm_list()[SM_OUTPUTS]
        pos = sm.start
        mem = self.mem
        for m in self.rx_maps:
            n = m.byte_length
            values = m.unpack(mem[pos:pos + n])
            pos += n
            # A value the map's struct unpacked is in its data type's range by construction: of
            # Variable.check_value only the object's own limits are left (every output object of
            # every slave, every cycle).
            in_type_range = m.byte_aligned
            for var, value in zip(m.variables, values, strict=True):
                try:
                    var.set(value, check=not in_type_range or var.high_limit is not None
                            or var.low_limit is not None)
                except SdoAbortError:
                    pass  # as an RPDO: a refused value leaves the object unchanged

    def _pack_inputs(self) -> None:
        if self.tx_maps:
            self._write_inputs(b"".join(m.pack() for m in self.tx_maps))

    def _write_inputs(self, data: bytes) -> None:
        """The inputs' bytes into the SM3 buffer (packed here, or by the application's compiled cycle)."""
        start = self._sm_list()[SM_INPUTS].start
        self.mem[start:start + len(data)] = data

    def _cycle(self, now_ns: int) -> None:
        offer = self.offer
        # (offered where the drive's SYNC is the only hook before the outputs and none runs
        # between them and the inputs: what the compiled cycle stands in for)
        if offer is not None and len(self.pre_output_hooks) == 1 and not self.cycle_hooks:
            fresh = self.al.state is AlState.OP and self._outputs_fresh
            if fresh:
                start = self._sm_list()[SM_OUTPUTS].start
                offer.rx = bytes(self.mem[start:start + self.output_bytes])
            offer.taken = False
            self.pre_output_hooks[0](None, now_ns)
            offer.rx = None
            if offer.taken:
                if fresh:
                    self._outputs_fresh = False
                if self.tx_maps:
                    self._write_inputs(offer.tx)
                self.cycles += 1
                return
        else:
            for hook in self.pre_output_hooks:
                hook(None, now_ns)
        # The firmware takes over outputs on the SM2 buffer's write event only: after a lost
        # frame it sees no new write (as a CANopen drive sees no RPDO), not the old one again.
        if self.al.state is AlState.OP and self._outputs_fresh:
            self._outputs_fresh = False
            self._apply_outputs()
        for hook in self.cycle_hooks:
            hook(None, now_ns)
        self._pack_inputs()
        self.cycles += 1

    # --- SYNC0 ----------------------------------------------------------------------------
    def _stop_sync0(self) -> None:
        if self._sync0_timer is not None:
            self._sync0_timer.cancel()
            self._sync0_timer = None

    def _configure_sync0(self) -> None:
        self._stop_sync0()
        dc = self.dc
        act = self.mem[Reg.DC_ACTIVATION]
        cycle = self._u(Reg.DC_SYNC0_CYCLE_TIME, 4)
        if dc is None or self._clock is None or act & 0x03 != 0x03 or cycle == 0:
            return
        start = self._u(Reg.DC_SYNC0_START_TIME, 8)
        now_sys = dc.system_ns(self._now_ns)
        k = 0 if start > now_sys else (now_sys - start) // cycle + 1
        self._sync0_number = int(k)
        # The pulse train runs on the start time and cycle of its activation: every write to
        # either (or to 0x0981) comes back here (_sync_config_written), so the registers need
        # not be read again at every pulse (16 000 a second per slave on the up-axis).
        self._sync0_start, self._sync0_cycle = start, cycle
        self._schedule_sync0()

    def _schedule_sync0(self) -> None:
        assert self.dc is not None and self._clock is not None
        due = self._sync0_start + self._sync0_number * self._sync0_cycle
        when = self.dc.true_ns_at_system(due) + self.dc.jitter.sample_ns()
        self._sync0_timer = self._clock.call_at_ns(when, self._on_sync0, self._sync0_number, due)

    def _on_sync0(self, number: int, due: int) -> None:
        assert self._clock is not None
        now = self._clock.now_ns()
        events = self.sync0_events
        events.append(Sync0Event(number, due, now))
        if len(events) > 2 * SYNC0_EVENTS_KEPT:
            # a daemon runs for days at up to 16 kHz: the record of the pulses is bounded
            del events[:SYNC0_EVENTS_KEPT]
        self._sync0_number = number + 1
        self._schedule_sync0()
        self._now_ns = now
        if self.alive and self.al.state in (AlState.SAFE_OP, AlState.OP):
            self._cycle(now)
