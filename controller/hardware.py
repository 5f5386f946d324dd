"""Hardware selection: `hardware.kind` sim | can -> a bus, a DriveNetwork, a ControlLoop.

- sim: a python-can `virtual` bus on `hardware.can.channel`, one SimulatedDrive per
  present joint (a JointPlant + Human behind each, controller/sim/exoskeleton.py
  SimulatedExoskeleton), and the master DriveNetwork on its own end of the same bus.
- can: a python-can bus from `hardware.can` (interface, channel, bitrate); what it
  leaves out (interface unset or "config", channel unset) python-can's own
  configuration decides (~/.canrc, /etc/can.conf, CAN_INTERFACE, CAN_CHANNEL, ...).

Both give the same master code path (controller/canopen/network.py DriveNetwork).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from controller.canopen.errors import DriveError
from controller.config import ConfigError, Params
from controller.loop import ControlLoop, DriveNetworkLike

if TYPE_CHECKING:
    from controller.canopen.scan import NodeReport

__all__ = [
    "DriveError",
    "Hardware",
    "HardwareError",
    "build_controller",
    "open_can_bus",
    "open_hardware",
    "scan_drives",
]


class HardwareError(RuntimeError):
    """The configured hardware cannot be opened; the message names it and why, in one
    line (it travels from a control process to its parent, so it keeps to one arg)."""


@dataclass
class Hardware:
    """What a ControlLoop runs against; close() releases all of it."""

    network: DriveNetworkLike
    bus: can.BusABC | None = None
    sim: Any = None  # controller.sim.SimulatedExoskeleton when kind = sim
    _closers: list[Callable[[], None]] = field(default_factory=list)

    def interaction(self) -> dict[str, float]:
        """The simulated user's cuff torque per leg (Nm); {} on real hardware."""
        return self.sim.interaction() if self.sim is not None else {}

    def close(self) -> None:
        for close in reversed(self._closers):
            with contextlib.suppress(Exception):
                close()
        self._closers.clear()


@contextlib.contextmanager
def _quiet_can_logging() -> Iterator[None]:
    # python-can's interfaces log warnings about optional libraries while they load
    # ("uptime library not available", ...); the error raised below says what matters
    logger = logging.getLogger("can")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def open_can_bus(params: Params) -> can.BusABC:
    """The python-can bus of `hardware.can`; python-can's own configuration fills in
    what it leaves out (interface unset or "config", channel unset, and the bitrate
    where that configuration gives one). HardwareError, naming interface, channel and
    the system's reason, if it cannot be opened (no such device, a vendor library
    missing, an unknown interface name)."""
    c = params.hardware.can
    own = c.interface in (None, "config")
    if own:
        try:
            can.util.load_config()  # files and environment, as can.Bus() reads them
        except can.CanInterfaceNotImplementedError:
            raise HardwareError(
                "no CAN interface is configured: set hardware.can.interface and "
                "hardware.can.channel (e.g. --set hardware.can.interface=socketcan "
                "--set hardware.can.channel=can0) or python-can's own configuration "
                "(~/.canrc, /etc/can.conf, CAN_INTERFACE / CAN_CHANNEL)"
            ) from None
    try:
        with _quiet_can_logging():
            if not own:
                return can.Bus(interface=c.interface, channel=c.channel, bitrate=c.bitrate)
            found = can.util.load_config()  # files and environment, as can.Bus() reads them
            kwargs: dict[str, Any] = {} if "bitrate" in found else {"bitrate": c.bitrate}
            if c.channel is not None:
                kwargs["channel"] = c.channel
            return can.Bus(**kwargs)
    except Exception as exc:  # python-can raises OSError, CanError, even NameError here
        reason = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
        what = (
            "python-can's own configuration (~/.canrc, /etc/can.conf, CAN_INTERFACE)"
            if own
            else f"interface {c.interface!r}, channel {c.channel!r}"
        )
        raise HardwareError(f"cannot open the CAN bus: {what}: {reason}") from None


def scan_drives(
    params: Params, nodes: Iterable[int] = (), listen_s: float = 0.3, dcf: Path | None = None
) -> list[NodeReport]:
    """`exoassist drives`: every drive on the configured bus (the simulator's own drives
    when hardware.kind is "sim" and no interface is given) scanned without changing
    anything, and checked against the config and, with `dcf`, a vendor DCF/EDS
    (controller/canopen/scan.py). HardwareError if the bus cannot be opened,
    ConfigError if the DCF cannot be read."""
    import canopen

    from controller.canopen import scan

    dcf_od = None
    if dcf is not None:
        try:
            dcf_od = canopen.import_od(str(dcf))
        except Exception as exc:  # a file that is not a DCF: one line, not a traceback
            raise ConfigError(f"--dcf {dcf}: cannot read it: {exc}") from None
    joints = params.hardware.joints
    timeout = min(params.hardware.can.sdo_timeout_s, 0.2)
    sim = None
    service = None
    if params.hardware.kind == "sim" and params.hardware.can.interface is None:
        from controller.sim.bus import open_virtual
        from controller.sim.channel import SimulatedBus

        sim = SimulatedBus(params)
        bus: can.BusABC = open_virtual(sim.channel)
        service = sim.pump
    else:
        bus = open_can_bus(params)
    try:
        reports = scan.scan(bus, joints, nodes=nodes, listen_s=listen_s,
                            sdo_timeout_s=timeout, service=service)  # fmt: skip
    finally:
        bus.shutdown()
        if sim is not None:
            sim.close()
    return scan.check(reports, joints, dcf_od, params.control.torque_limit)


def open_hardware(
    params: Params,
    *,
    scenario: str = "stop-go",
    duration: float = 120.0,
    drive_mode: str = "config",
    repeat: bool = False,
    wall_clock: bool | None = None,
) -> Hardware:
    """Bus + drives for `params.hardware.kind`; the scenario only matters for sim.

    `wall_clock` (sim): the plants advance by the wall time between SYNCs, so that a
    paced loop's late cycles reach them; None: for open-ended (`repeat`) runs, which
    are paced (serve), not for the others (headless, deterministic)."""
    from controller.canopen.network import DriveNetwork, NetworkSettings

    if params.hardware.kind == "sim":
        from controller.sim.exoskeleton import SimulatedExoskeleton

        wall = repeat if wall_clock is None else wall_clock
        sim = SimulatedExoskeleton(
            params, scenario, duration, drive_mode=drive_mode, repeat=repeat, wall_clock=wall
        )
        try:
            network = sim.master_network()  # DriveNetwork(bus, joints, ..., after_sync=pump)
        except BaseException:
            sim.close()
            raise
        hw = Hardware(network, None, sim)
        hw._closers += [sim.close, network.close]
        return hw
    bus = open_can_bus(params)
    try:
        # real drives time our heartbeat in real time: so does the master (a loop that
        # runs late still beats every heartbeat_ms, not every heartbeat_ms of cycles)
        network = DriveNetwork(
            bus, params.hardware.joints, NetworkSettings.of(params), clock=time.monotonic
        )
    except BaseException:
        bus.shutdown()
        raise
    hw = Hardware(network, bus)
    hw._closers += [bus.shutdown, network.close]
    return hw


def build_controller(
    params: Params,
    *,
    rt_priority: int | None = None,
    own_interpreter: bool = False,
    **kwargs: Any,
) -> tuple[ControlLoop, Hardware]:
    """A ControlLoop on the configured hardware (not yet started: call start() or
    run_for()); `loop.close()` stops it and releases the hardware. `own_interpreter`:
    nothing else of weight runs in this process (ControlLoop's "auto" pacing). kwargs
    go to open_hardware (scenario, duration, drive_mode, repeat, wall_clock)."""
    hw = open_hardware(params, **kwargs)
    loop = ControlLoop(
        params,
        hw.network,
        interaction=hw.interaction if hw.sim is not None else None,
        on_close=hw.close,
        rt_priority=rt_priority,
        own_interpreter=own_interpreter,
    )
    return loop, hw
