"""The project's own gymnasium environments, registered under the ``d2t2/`` namespace."""


def register_envs() -> None:
    """Register every d2t2 environment with gymnasium (idempotent)."""
