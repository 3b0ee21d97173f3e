"""The root of the project's exceptions, shared by both processes (a module of its own,
so that every module of this package can import it without importing the package's
DBC reader)."""


class HilError(Exception):
    """Base class of every error the project raises on purpose: the gateway's
    (``gateway.config.GatewayError``), the emulator's
    (``plant_emulator.params.PlantEmulatorError``) and this package's own."""
