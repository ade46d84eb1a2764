"""Which body to drive: the twin or a Nomad 200, chosen by the config."""

from __future__ import annotations

from dataclasses import replace

from controller.cli.config import Config, ConfigError
from controller.runtime.evaluation import twin_for_drive
from drivers.base import Driver
from drivers.nomad200.serial import Nomad200Driver
from sim.maps import load_map


def make_driver(config: Config, *, bumper_margin_m: float = 0.0) -> Driver:
    """Build the driver the config names (not yet connected).

    ``bumper_margin_m`` is for a twin that learns (``CycleSettings.contact_margin_m``): its
    bumpers close that far before the body touches. A robot's bumpers are its own.

    Raises:
        ConfigError: a setting the body needs is missing or cannot be honoured.
    """
    kind = config.driver.kind
    if kind == "sim":
        # The twin ``evaluate --seed`` drives: the same start and sonar noise.
        driver = twin_for_drive(
            load_map(config.sim.map),
            config.sim.seed,
            noise=config.sim.noise,
            bumper_margin_m=bumper_margin_m,
        )
        if not config.sim.place:
            # A twin that cannot be teleported stands in for a real robot: the learner's
            # relocations are driven back by odometry, as on a Nomad 200.
            driver.capabilities = replace(driver.capabilities, place=False)
        return driver
    if kind == "nomad200":
        d = config.driver
        if not d.port:
            raise ConfigError(
                "[driver] port is required for a Nomad 200 (for example /dev/ttyUSB0); "
                "give it in the config file or with --port"
            )
        return Nomad200Driver(
            d.port,
            baud=d.baud,
            scout=d.scout,
            watchdog_s=d.watchdog_s,
            reply_timeout_s=d.reply_timeout_s,
            bumper_angles_deg=d.bumper_angles_deg,
            observation=d.observation,  # type: ignore[arg-type]
        )
    raise ConfigError(f"[driver] kind {kind!r} is not a body this program can drive")
