"""An EtherCAT-like bus carrying the CiA 301 application layer (CoE) of servonet's nodes.

frame (Ethernet II / 0x88A4 datagrams), slave (ESC emulation + the CiA 301 device behind it),
al (AL state machine), coe (mailbox + SDO through our SdoServer), dc (distributed clocks, SYNC0),
bus (the line on the Clock), master (start-up, CoE SDO, cyclic LRW), pcap, capacity.
"""

from fieldbus.ethercat.bus import EthercatBus
from fieldbus.ethercat.master import EthercatMaster
from fieldbus.ethercat.slave import EthercatSlave, add_ethercat_objects

__all__ = ["EthercatBus", "EthercatMaster", "EthercatSlave", "add_ethercat_objects"]
