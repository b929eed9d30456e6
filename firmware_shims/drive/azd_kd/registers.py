"""The AZD-KD register map and the configurable I/O bit table: the one place that knows
addresses and bit positions, shared by the real client, the simulated driver, `rcs drive` and
the docs.

Every value is 32 bits over two holding registers, upper word at the lower address. Addresses
are PDU (0-based) addresses; mbpoll's default 1-based references are one higher.

Sources, for every register and function code used here: Oriental Motor's AZ Series manual
HM-60262E ("Function Edition"), Modbus RTU chapter — its function-code list (03h read holding
registers, 06h write one, 10h write several), the register address list (direct data operation
0058h–0067h, driver input command 007Ch/007Dh, driver output status 007Eh/007Fh, present alarm
0080h, command position 00C6h, feedback position 00CCh, alarm reset maintenance command 0180h)
and the NET-IN/NET-OUT bit assignments (factory defaults in `BitTable`). The addresses are
cross-checked against Oriental Motor's own sample code for its ROS package (om_modbus_master:
direct data written to address 88 = 0058h, eight 32-bit values ending in trigger 1) and a
public AZ Arduino library (VJ_OrientalMaster: the same block, the output status read as the
single lower word 007Fh). The PDF itself was not at hand when this was written: check a
register against the manual before giving it a new use.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

# Direct data operation block: one FC16 write of DIRECT_COUNT registers from DIRECT_BLOCK.
DIRECT_BLOCK = 0x0058
DIRECT_DATA_NO = 0x0058  # operation data No. (0 here)
DIRECT_TYPE = 0x005A  # operation type
DIRECT_POSITION = 0x005C  # target, steps (signed)
DIRECT_SPEED = 0x005E  # Hz (steps/s)
DIRECT_RATE = 0x0060  # starting/changing rate, 1 = 0.001 kHz/s (= 1 Hz/s)
DIRECT_STOP_RATE = 0x0062  # stopping deceleration, same unit
DIRECT_CURRENT = 0x0064  # operating current, 1 = 0.1 %
DIRECT_TRIGGER = 0x0066  # 1 = reflect all data and start
DIRECT_COUNT = 16

#: function codes the driver documents (HM-60262E, Modbus RTU, function codes) and this code
#: uses; the simulated driver refuses any other with exception 1 (illegal function)
FC_READ_HOLDING = 0x03
FC_WRITE_SINGLE = 0x06
FC_WRITE_MULTIPLE = 0x10
#: read/write multiple registers (write first, then read, in one transaction): Oriental's
#: Modbus RTU node uses it for the AZ generation (its AZ "ID share" samples)
FC_READ_WRITE = 0x17
FUNCTION_CODES = frozenset({FC_READ_HOLDING, FC_WRITE_SINGLE, FC_WRITE_MULTIPLE, FC_READ_WRITE})

OP_ABSOLUTE = 1
OP_INCREMENTAL_COMMAND = 2
OP_INCREMENTAL_FEEDBACK = 3
TRIGGER_ALL = 1

INPUT_COMMAND = 0x007C  # driver input command (bits in the lower word, 0x007D)
OUTPUT_STATUS = 0x007E  # driver output status (bits in the lower word, 0x007F)
OUTPUT_STATUS_LOWER = 0x007F  # the lower word alone: every default bit lives there
ALARM_CODE = 0x0080  # present alarm code
COMMAND_POSITION = 0x00C6  # steps, signed
FEEDBACK_POSITION = 0x00CC  # steps, signed
ALARM_RESET = 0x0180  # maintenance command: 0 then 1 resets the alarm
# Reference setting (rcs drive zero). Not read in HM-60262E itself: the same addresses hold on
# the sister AR and CVD drives (HM-60506E register lists) and in Oriental's BLV-R CANopen manual
# HP-5143 p.94 (40C5h = 018Ah "presets the demand position"); a third-party AZ driver cites the
# neighbouring 0386h-038Ah block from HM-60262-6E p.404. Check with mbpoll before first use.
P_PRESET = 0x018A  # maintenance command P-PRESET: 0 then 1 makes the present position PRESET
PRESET_POSITION = 0x038C  # parameter "preset position", steps (signed); factory value 0

#: every register block the simulated driver implements: (start, register count)
SIM_BLOCKS: tuple[tuple[int, int], ...] = (
    (DIRECT_BLOCK, DIRECT_COUNT),
    (INPUT_COMMAND, 2),
    (OUTPUT_STATUS, 2),
    (ALARM_CODE, 2),
    (COMMAND_POSITION, 2),
    (FEEDBACK_POSITION, 2),
    (ALARM_RESET, 2),
    (P_PRESET, 2),
    (PRESET_POSITION, 2),
)
#: blocks a master may only read
READ_ONLY = frozenset({OUTPUT_STATUS, ALARM_CODE, COMMAND_POSITION, FEEDBACK_POSITION})


class BitTable(BaseModel):
    """Bit positions in the lower words of 0x007D (inputs) and 0x007F (outputs). They are driver
    parameters on the AZ series; these are the factory defaults."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    ready: int = Field(default=5, ge=0, le=31)
    alm_a: int = Field(default=7, ge=0, le=31)
    sys_bsy: int = Field(default=8, ge=0, le=31)
    move: int = Field(default=13, ge=0, le=31)
    in_pos: int = Field(default=14, ge=0, le=31)
    stop: int = Field(default=5, ge=0, le=31)  # input
    alm_rst: int = Field(default=7, ge=0, le=31)  # input
    zhome: int = Field(default=4, ge=0, le=31)  # input: return to home (ZHOME)
    # output "at the end of return-to-home and when position preset is executed": bit 4 in
    # the sister CVD's default output table; no AZ-specific source found (assign it to bit 4
    # on the driver, or set this to where it is)
    home_end: int = Field(default=4, ge=0, le=31)

    def status(self, word: int) -> dict[str, bool]:
        """Output status by name."""
        return {name: bool(word >> getattr(self, name) & 1) for name in OUTPUT_NAMES}

    def word(self, **bits: bool) -> int:
        return sum(1 << getattr(self, name) for name, on in bits.items() if on)

    @property
    def outputs_in_lower_word(self) -> bool:
        """Every output bit read is in 0x007F, so one register of status is enough."""
        return all(getattr(self, n) < 16 for n in OUTPUT_NAMES)


OUTPUT_NAMES = ("ready", "alm_a", "sys_bsy", "move", "in_pos", "home_end")


def read_frame_bytes(count: int) -> tuple[int, int]:
    """FC03 on the line: request (id, fc, address, count, CRC) and reply (id, fc, byte count,
    data, CRC) sizes in characters."""
    return 8, 5 + 2 * count


def write_frame_bytes(count: int) -> tuple[int, int]:
    """FC10 (16): request (id, fc, address, count, byte count, data, CRC) and reply sizes."""
    return 9 + 2 * count, 8


def read_write_frame_bytes(read_count: int, write_count: int) -> tuple[int, int]:
    """FC17 (23): request (id, fc, read address/count, write address/count, byte count, data,
    CRC) and reply (id, fc, byte count, data, CRC) sizes."""
    return 13 + 2 * write_count, 5 + 2 * read_count


def wire_time_s(
    frames: list[tuple[int, int]] | tuple[tuple[int, int], ...],
    char_s: float,
    *,
    silences: bool = True,
    silence_s: float | None = None,
    reply_delay_s: float = 0.0,
) -> float:
    """The least time these transactions can take on the line: every character, plus (with
    `silences`) the silence RTU requires before each request and each reply (`silence_s`, the
    spec's t3.5; by default 3.5 characters), plus the driver's transmission waiting time
    before each reply (`reply_delay_s`)."""
    chars = float(sum(req + rep for req, rep in frames))
    t = chars * char_s
    if silences:
        gap = 3.5 * char_s if silence_s is None else silence_s
        t += 2 * gap * len(frames)
    return t + reply_delay_s * len(frames)


def to_registers(value: int) -> list[int]:
    """Signed 32-bit → [upper, lower]."""
    if not -(1 << 31) <= value < (1 << 31):
        raise ValueError(f"{value} does not fit in 32 bits")
    v = value & 0xFFFFFFFF
    return [v >> 16, v & 0xFFFF]


def from_registers(regs: list[int], index: int = 0) -> int:
    """[upper, lower] at `index` → signed 32-bit."""
    v = (regs[index] << 16) | regs[index + 1]
    return v - (1 << 32) if v & 0x80000000 else v


def direct_block(
    *,
    op_type: int,
    position_steps: int,
    speed_hz: int,
    rate_hz_s: int,
    stop_rate_hz_s: int,
    current_permille: int,
    trigger: int = TRIGGER_ALL,
    data_no: int = 0,
) -> list[int]:
    """The 16 registers of one direct-data move, written with one FC16."""
    words: list[int] = []
    for value in (
        data_no,
        op_type,
        position_steps,
        speed_hz,
        rate_hz_s,
        stop_rate_hz_s,
        current_permille,
        trigger,
    ):
        words += to_registers(value)
    return words


#: AZ-series alarm codes (HM-60262E alarm list; check a code against the manual before
#: acting on its name).
ALARM_NAMES: dict[int, str] = {
    0x10: "excessive position deviation",
    0x20: "overcurrent",
    0x21: "main circuit overheat",
    0x22: "overvoltage",
    0x23: "main power off",
    0x25: "undervoltage",
    0x26: "motor overheat",
    0x28: "sensor error",
    0x2A: "ABZO sensor communication error",
    0x30: "overload",
    0x31: "overspeed",
    0x33: "absolute position error",
    0x34: "command pulse error",
    0x41: "EEPROM error",
    0x42: "sensor error at power on",
    0x43: "rotation error at power on",
    0x44: "encoder EEPROM error",
    0x45: "motor combination error",
    0x4A: "return-to-home incomplete",
    0x60: "±LS both sides active",
    0x61: "reverse ±LS connection",
    0x62: "return-to-home operation error",
    0x63: "no HOMES",
    0x64: "TIM, Z, SLIT signal error",
    0x66: "hardware overtravel",
    0x67: "software overtravel",
    0x68: "HWTO input detection",
    0x6A: "return-to-home operation offset error",
    0x6D: "mechanical overtravel",
    0x70: "operation data error",
    0x71: "electronic gear setting error",
    0x72: "wrap setting error",
    0x81: "network bus error",
    0x83: "communication switch setting error",
    0x84: "RS-485 communication error",
    0x85: "RS-485 communication timeout",
    0x8E: "network converter error",
    0xF0: "CPU error",
}

#: what to do about an alarm, where there is something specific to say
ALARM_HINTS: dict[int, str] = {
    0x10: "the load blocked the carriage: check for a jam, then reset the alarm",
    0x30: "overload (often at an end stop): free the carriage, check the stroke, reset",
    0x66: "the carriage reached a limit sensor: move it back inside the stroke, then reset",
    0x67: "target beyond the software limits: check the stroke configuration, then reset",
    0x70: "the driver refused the operation data: check speed/rate/type written",
    0x84: "RS-485 framing/parity errors: check wiring, termination, baud and parity",
    0x85: "the driver saw no master traffic: check the cable and the master daemon",
}


def alarm_name(code: int) -> str:
    if code == 0:
        return "no alarm"
    return ALARM_NAMES.get(code, f"unknown alarm 0x{code:02X}")


def alarm_hint(code: int) -> str:
    return ALARM_HINTS.get(code, "see the AZ manual (HM-60262E) alarm list, then reset the alarm")
