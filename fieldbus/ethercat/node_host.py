"""A CiA 301 node behind an ESC: the EtherCAT counterpart of :class:`fieldbus.host.NodeHost`.

The node is the same frame-and-time object that runs on CAN (a CiA 402
:class:`drives.node.DriveNode`, say): it never learns which bus it is on. Its
firmware loop keeps running on the clock under a :class:`NodeHost`; what the
ESC changes is the bus side:

* its SDO server answers CoE requests (ETG.1000.6, 5.6.2: the CoE SDO carries
  the CiA 301 SDO frame), through the very :class:`SdoServer` of its device;
* process data lies in the ESC's image, compiled from its PDO mapping
  (0x1600../0x1A00..) when the master asks for SAFE-OP; the PDOs valid on CAN are the default
  assignment (0x1C12/0x1C13, :func:`assign_valid_pdos`), re-mappable by the master in PRE-OP;
* each process-data cycle (SYNC0 in DC mode) the node is handed a SYNC frame
  *before* the ESC applies the new outputs: what a CANopen device does at SYNC
  (CiA 301, 7.2.5). A drive there brings its plant up to the instant with the
  set-points it has and samples its actual values, and only then takes over the
  new set-points, as with a synchronous RPDO. The SYNC consumer's loss
  supervision (0x1006) sees these SYNCs too;
* frames the node sends go to :meth:`EthercatSlave.forward`: an EMCY becomes a
  CoE emergency (ETG.1000.6, 5.6.4); PDOs, heartbeats and boot-ups have no
  meaning on EtherCAT and are dropped.
"""

from __future__ import annotations

from typing import Protocol

import can

from fieldbus.cia301.device import CanopenDevice
from fieldbus.cia301.od import ObjectDictionary
from fieldbus.cia301.service import frame
from fieldbus.clock import Clock
from fieldbus.ethercat.dc import DcClock, JitterModel
from fieldbus.ethercat.sii import SlaveDescription, describe, encode_sii
from fieldbus.ethercat.slave import CycleOffer, EthercatSlave, assign_valid_pdos
from fieldbus.host import NodeHost
from fieldbus.transport import FrameCallback


def slave_description(od: ObjectDictionary, node_id: int, *, dc: bool = True,
                      product_name: str | None = None) -> SlaveDescription:
    """What the SII of a CANopen node behind its ESC holds (and its ESI file says): the OD's
    identity and its PDOs valid on CAN as the default assignment (:func:`assign_valid_pdos`, done
    here if not yet), the node ID as the configured station alias. The SII describes the product
    (every unit carries the same, but for its serial number and station alias), so it names the
    product (``product_name``) when 0x1008 names the unit."""
    assign_valid_pdos(od)
    return describe(od, station_alias=node_id, dc=dc, name=product_name)


class CanopenNode(Protocol):
    """What :class:`SlaveNodeHost` needs of a node: the Processable interface, its boot and device."""

    device: CanopenDevice

    def boot(self, now_ns: int) -> list[can.Message]: ...

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]: ...

    def process(self, now_ns: int) -> list[can.Message]: ...

    def next_deadline_ns(self) -> int | None: ...


class _ToSlave:
    """The node's transmit side: every frame it sends is handed to its ESC; nothing is received
    (there are no CAN frames on EtherCAT; the SYNC is handed over by the cycle hook)."""

    def __init__(self, slave: EthercatSlave) -> None:
        self.slave = slave

    def send(self, msg: can.Message) -> None:
        self.slave.forward([msg])

    def add_receiver(self, callback: FrameCallback) -> None:
        pass


class SlaveNodeHost:
    """Runs ``node`` behind a new :class:`EthercatSlave` (``self.slave``: attach it to a bus).

    The slave's configured station alias (0x0012, from its SII) is the node ID, as a CoE drive's
    rotary switches set it, so a master finds each node whatever its place on the line.
    """

    def __init__(self, node: CanopenNode, clock: Clock, *, name: str = "", dc: bool = True,
                 dc_clock: DcClock | None = None, jitter: JitterModel | None = None,
                 product_name: str | None = None) -> None:
        self.node = node
        self.clock = clock
        device = node.device
        # Power-on: the node's initialisation; its boot-up frame has no meaning on EtherCAT, where
        # the ESC's state machine (ETG.1000.6 6.4), not NMT, says when the device is up: no NMT
        # reset time, the CANopen side is ready at once.
        device.set_reset_times(0.0, 0.0)
        node.boot(clock.now_ns())
        assign_valid_pdos(device.od)
        sii = encode_sii(slave_description(device.od, device.node_id, dc=dc, product_name=product_name))
        self.slave = EthercatSlave(device, name=name or f"node {device.node_id}", dc=dc, dc_clock=dc_clock,
                                   jitter=jitter, sii=sii)
        # The ESC packs the inputs from the mapped objects each cycle; the TPDO frames the device
        # would build at its SYNC have no meaning here (_ToSlave would drop them): not built.
        device.pdo.sync_tpdo_frames = False
        if hasattr(node, "esc_offer"):
            # a drive whose compiled SYNC can take the ESC's cycle (drives.cyclic.EscCompiledSync)
            offer = CycleOffer()
            self.slave.offer_cycles(offer)
            node.esc_offer = offer
        self.host = NodeHost(node, clock, _ToSlave(self.slave))
        self._sync = frame(device.sync.can_id)
        self.slave.add_cycle_hook(self._on_cycle, before_outputs=True)

    def start(self) -> None:
        """Start the node's own timers (its control cycle, heartbeat, SDO timeouts) on the clock."""
        self.host.start()

    def stop(self) -> None:
        self.host.stop()

    def _on_cycle(self, _counter: int | None, now_ns: int) -> None:
        if self.host.running:
            self.host.emit(self.node.on_frame(self._sync, now_ns))
