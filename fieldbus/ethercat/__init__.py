"""An EtherCAT-like bus carrying the CiA 301 application layer (CoE) of servonet's nodes.

frame (Ethernet II / 0x88A4 datagrams), slave (ESC emulation + the CiA 301 device behind it),
al (AL state machine), coe (mailbox) with coe_sdo (CoE SDO and SDO information on the device's
OD), sii (the SII EEPROM and its registers), esi (the ESI file), dc (distributed clocks, SYNC0),
bus (the line on the Clock), raw_socket (the line on a real interface, for real masters), master
(start-up, CoE SDO, cyclic LRW), link, capacity.
"""

from fieldbus.ethercat.bus import EthercatBus
from fieldbus.ethercat.master import EthercatMaster
from fieldbus.ethercat.slave import EthercatSlave, add_ethercat_objects

__all__ = ["EthercatBus", "EthercatMaster", "EthercatSlave", "add_ethercat_objects"]
