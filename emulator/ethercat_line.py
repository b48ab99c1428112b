"""The drives of a machine file as a line of EtherCAT slaves on a network interface.

Each ``[axes.*]`` drive (:func:`emulator.build.build_drives`, the gantry's coupled mechanics
included) sits behind its own emulated ESC (:class:`SlaveNodeHost`), in the order of the machine
file, on a :class:`RawEthercatLine`: whatever master is on the other end of the interface (SOEM,
IgH, TwinCAT) scans, configures and runs them. There is no servonet master here: this is the
``--drives-only`` machine of ``servonet run --ethercat-iface``.

Each ESC's free-running clock starts at its own instant and runs a few ppm off, as real crystals
do; the master's distributed-clocks set-up (offsets, drift compensation) has real work to do.
"""

from __future__ import annotations

from dataclasses import dataclass

from drives.node import DriveConfig, DriveNode, build_drive_od
from emulator.build import build_drives, drive_config
from fieldbus.clock import Clock
from fieldbus.ethercat.dc import DcClock
from fieldbus.ethercat.node_host import SlaveNodeHost, slave_description
from fieldbus.ethercat.raw_socket import RawEthercatLine
from fieldbus.ethercat.sii import SlaveDescription
from fieldbus.trace.pcap import EthernetPcapWriter
from master.config import MachineConfig

#: The product the SII and the ESI name: the drive's own default 0x1008. The machine builder names
#: each unit after its axis in 0x1008 ("... drive X1"); that stays readable over CoE.
PRODUCT_NAME = DriveConfig().device_name
#: Crystal errors of the ESCs, in line order (repeated past six).
DC_DRIFTS_PPM = (0.0, 12.0, -8.0, 5.0, -15.0, 9.0)


@dataclass
class EthercatWireLine:
    """The line, its slaves' hosts and the drives, by axis name."""

    config: MachineConfig
    line: RawEthercatLine
    hosts: dict[str, SlaveNodeHost]
    drives: dict[str, DriveNode]

    def start(self) -> None:
        """Start the drives' own timers and plug the line in (inside the running loop)."""
        for host in self.hosts.values():
            host.start()
        self.line.open()

    def stop(self) -> None:
        self.line.close()
        for host in self.hosts.values():
            host.stop()


def machine_slave_descriptions(config: MachineConfig) -> dict[str, SlaveDescription]:
    """What each drive's SII holds, by axis name: the drive's OD as the line builds it (without
    building the drives' simulation), through :func:`slave_description`."""
    out: dict[str, SlaveDescription] = {}
    for axis in config.axes:
        od = build_drive_od(axis.node_id, drive_config(axis, config.cycle_s))
        out[axis.name] = slave_description(od, axis.node_id, product_name=PRODUCT_NAME)
    return out


def build_ethercat_wire_line(config: MachineConfig, iface: str, clock: Clock, *,
                             trace: EthernetPcapWriter | None = None) -> EthercatWireLine:
    """The machine's drives behind ESCs on ``iface`` (not opened yet: :meth:`EthercatWireLine.start`)."""
    line = RawEthercatLine(iface, clock, trace=trace)
    drives = build_drives(config)
    hosts: dict[str, SlaveNodeHost] = {}
    for k, (name, drive) in enumerate(drives.items()):
        dc_clock = DcClock(start_ns=1_000_000_007 * (k + 3), drift_ppm=DC_DRIFTS_PPM[k % len(DC_DRIFTS_PPM)])
        host = SlaveNodeHost(drive, clock, name=name, dc_clock=dc_clock, product_name=PRODUCT_NAME)
        line.attach(host.slave)
        hosts[name] = host
    return EthercatWireLine(config, line, hosts, drives)
