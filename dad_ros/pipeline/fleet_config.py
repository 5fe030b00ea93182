"""The fleet sync parameters' cross-field rule, kept apart so node_config stays one table."""

from __future__ import annotations

from dad_ros.errors import ConfigError
from dad_ros.mapping.backend import URI_SCHEMES

__all__ = ['fleet_sync_problem']


def fleet_sync_problem(fleet_uri: str, fleet_robot: str, map_path: str) -> None:
    """Refuse fleet sync settings that cannot work, with one line naming the parameter."""
    if not fleet_uri:
        return
    if not fleet_uri.startswith(URI_SCHEMES):
        msg = f'parameter fleet_uri = {fleet_uri!r}: give a postgresql:// URI (empty: no sync)'
        raise ConfigError(msg)
    if map_path.startswith(URI_SCHEMES):
        msg = ('fleet_uri is set but map_path is a fleet map URI already: the sync thread '
               'syncs an embedded map (give map_path a directory, or leave fleet_uri empty)')
        raise ConfigError(msg)
    if not fleet_robot:
        msg = 'fleet_uri is set but fleet_robot is empty: give the name this robot uploads as'
        raise ConfigError(msg)
