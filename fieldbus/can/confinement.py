"""ISO 11898-1 fault confinement: error counters, error states, error frames.

The rules (ISO 11898-1:2015 clause 12.1.4, "fault confinement rules"; the
same list a..l as in Bosch CAN 2.0 section 8):

1. A receiver that detects an error: REC + 1 (rule a).
2. A receiver that sees a dominant bit as the first bit after sending its
   error flag: REC + 8 (rule b). It detected the error first; the dominant
   bit is the other nodes' flags echoing it.
3. A transmitter that sends an error flag: TEC + 8 (rule c), except
   (c1) when it is error-passive, the error is an ACK error, and it sees no
   dominant bit while sending its passive error flag; (c2) for a stuff error
   in arbitration on a recessive stuff bit (not modelled: we never inject it).
4. Rules d..f (bit errors while sending an error/overload flag, more than 7
   dominant bits after a flag) are not produced by the simulator, which never
   corrupts error flags; they are left out.
5. Successful transmission (ACK seen, no error until EOF end): TEC - 1 unless 0 (rule g).
6. Successful reception (no error up to the ACK slot, ACK sent): REC - 1 if
   1..127; if REC > 127 it is set to a value between 119 and 127 (rule h) --
   this model sets :data:`REC_AFTER_PASSIVE_RECEPTION` = 119.
7. Error-passive when TEC > 127 or REC > 127; bus-off when TEC > 255; back to
   error-active when both are <= 127 (rules i, j, k).
8. Bus-off -> error-active with both counters 0 after 128 occurrences of 11
   consecutive recessive bits (rule l).

Error frame on the bus: error flag (6 bits: dominant from an error-active
node, recessive from an error-passive one) + error delimiter (8 recessive).
Superposition of several nodes' flags (up to 12 flag bits) is not modelled:
an error frame counts 14 bits, then 3 intermission bits. An error-passive
transmitter additionally waits 8 bits of "suspend transmission" before it may
start its next frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

ERROR_FLAG_BITS = 6
ERROR_DELIMITER_BITS = 8
ERROR_FRAME_BITS = ERROR_FLAG_BITS + ERROR_DELIMITER_BITS  # 14
SUSPEND_TRANSMISSION_BITS = 8
ERROR_PASSIVE_LIMIT = 127  # > 127: error-passive
BUS_OFF_LIMIT = 255  # TEC > 255: bus-off
ERROR_WARNING_LIMIT = 96  # not ISO; what controllers (SJA1000, socketcan) report as "warning"
BUS_OFF_RECOVERY_SEQUENCES = 128
RECOVERY_SEQUENCE_BITS = 11  # 11 consecutive recessive bits
REC_AFTER_PASSIVE_RECEPTION = 119  # rule h allows 119..127


class ErrorState(Enum):
    ERROR_ACTIVE = "error-active"
    ERROR_PASSIVE = "error-passive"
    BUS_OFF = "bus-off"


class ErrorKind(Enum):
    """What went wrong with a frame (ISO 11898-1 clause 10.11 error detection)."""

    BIT = "bit"  # the transmitter monitored a bit different from the one it sent
    STUFF = "stuff"  # six equal bits in the stuffed region
    CRC = "crc"  # received CRC differs; flag starts after the ACK delimiter
    FORM = "form"  # a fixed-form bit (delimiter, EOF) is dominant
    ACK = "ack"  # the transmitter saw no dominant bit in the ACK slot
    EOF_LAST_BIT = "eof-last-bit"  # dominant in the last EOF bit: receivers accept, the transmitter retries


@dataclass(slots=True)
class ErrorCounters:
    """TEC/REC of one CAN controller and the state they imply."""

    tec: int = 0
    rec: int = 0
    state: ErrorState = ErrorState.ERROR_ACTIVE
    recovery_sequences: int = 0  # counted while bus-off
    bus_off_count: int = 0

    @property
    def warning(self) -> bool:
        return self.tec >= ERROR_WARNING_LIMIT or self.rec >= ERROR_WARNING_LIMIT

    def _update_state(self) -> ErrorState:
        if self.state is ErrorState.BUS_OFF:
            return self.state
        if self.tec > BUS_OFF_LIMIT:
            self.state = ErrorState.BUS_OFF
            self.recovery_sequences = 0
            self.bus_off_count += 1
        elif self.tec > ERROR_PASSIVE_LIMIT or self.rec > ERROR_PASSIVE_LIMIT:
            self.state = ErrorState.ERROR_PASSIVE
        else:
            self.state = ErrorState.ERROR_ACTIVE
        return self.state

    # --- transmitter -----------------------------------------------------------------------
    def transmit_error(self, kind: ErrorKind, *, dominant_during_passive_flag: bool = False) -> ErrorState:
        """Rule c: TEC + 8, with exception c1 (passive, ACK error, no dominant bit during its flag)."""
        exception_c1 = (
            kind is ErrorKind.ACK
            and self.state is ErrorState.ERROR_PASSIVE
            and not dominant_during_passive_flag
        )
        if not exception_c1:
            self.tec += 8
        return self._update_state()

    def transmit_success(self) -> ErrorState:
        """Rule g."""
        if self.tec > 0:
            self.tec -= 1
        return self._update_state()

    # --- receiver --------------------------------------------------------------------------
    def receive_error(self, *, first_to_detect: bool = False) -> ErrorState:
        """Rule a (+1), plus rule b (+8) for the receiver whose flag is followed by others' flags."""
        self.rec += 9 if first_to_detect else 1
        return self._update_state()

    def receive_success(self) -> ErrorState:
        """Rule h."""
        if self.rec > ERROR_PASSIVE_LIMIT:
            self.rec = REC_AFTER_PASSIVE_RECEPTION
        elif self.rec > 0:
            self.rec -= 1
        return self._update_state()

    # --- bus-off recovery ------------------------------------------------------------------
    def recessive_sequences(self, count: int) -> ErrorState:
        """Rule l: count occurrences of 11 consecutive recessive bits while bus-off."""
        if self.state is ErrorState.BUS_OFF and count > 0:
            self.recovery_sequences += count
            if self.recovery_sequences >= BUS_OFF_RECOVERY_SEQUENCES:
                self.reset()
        return self.state

    @property
    def sequences_to_recovery(self) -> int:
        return max(0, BUS_OFF_RECOVERY_SEQUENCES - self.recovery_sequences)

    def reset(self) -> None:
        self.tec = 0
        self.rec = 0
        self.recovery_sequences = 0
        self.state = ErrorState.ERROR_ACTIVE


def error_flag_start_bit(kind: ErrorKind, stuffed_bits: int, bit_position: int | None) -> int:
    """Bit index (from SOF, stuffed) where the error flag begins.

    ``stuffed_bits`` is the length of SOF..CRC sequence after stuffing. A flag
    begins at the bit after the one where the error is detected (clause 10.11),
    except a CRC error, signalled after the ACK delimiter.
    """
    crc_delimiter = stuffed_bits
    ack_slot = stuffed_bits + 1
    ack_delimiter = stuffed_bits + 2
    last_eof = stuffed_bits + 9
    if kind is ErrorKind.CRC:
        return ack_delimiter + 1
    if kind is ErrorKind.ACK:
        return ack_slot + 1
    if kind is ErrorKind.EOF_LAST_BIT:
        return last_eof + 1
    if kind is ErrorKind.FORM:
        pos = crc_delimiter if bit_position is None else bit_position
        if not crc_delimiter <= pos <= last_eof - 1 or pos == ack_slot:
            raise ValueError(
                f"a form error is detected in a fixed-form field (bits {crc_delimiter}..{last_eof - 1} "
                f"except the ACK slot {ack_slot}), not at bit {pos}"
            )
        return pos + 1
    # BIT and STUFF errors happen in the stuffed region (a bit error may also hit the tail).
    if bit_position is None:
        pos = stuffed_bits // 2
    else:
        pos = bit_position
    limit = stuffed_bits - 1 if kind is ErrorKind.STUFF else last_eof
    if kind is ErrorKind.STUFF and pos < 5:
        raise ValueError(f"a stuff error needs six equal bits, so it cannot be detected at bit {pos}")
    if not 0 <= pos <= limit:
        raise ValueError(f"bit position {pos} is outside the frame region for a {kind.value} error (0..{limit})")
    return pos + 1
