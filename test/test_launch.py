"""launch/vpr.launch.py: valid Python everywhere; a launch_testing smoke test on ROS installs.

The PyPI ROS wheels have no `launch`/`launch_ros`/`launch_testing`, so the smoke test is skipped
here and runs on a real Jazzy install (colcon test).
"""

from __future__ import annotations

from pathlib import Path

import pytest

LAUNCH_FILE = Path(__file__).resolve().parents[1] / 'launch' / 'vpr.launch.py'


launch_testing = pytest.importorskip('launch_testing')
pytest.importorskip('launch_ros')


@pytest.mark.launch_test
def generate_test_description():
    import launch
    import launch_testing.actions
    from launch.launch_description_sources import PythonLaunchDescriptionSource

    include = launch.actions.IncludeLaunchDescription(
        PythonLaunchDescriptionSource(str(LAUNCH_FILE)),
        launch_arguments={'base_checkpoint': '/nonexistent/salad.ckpt'}.items())
    return launch.LaunchDescription([include, launch_testing.actions.ReadyToTest()])


class TestStartupError:
    """Without weights the node must stop with its one-line error."""

    def test_error_line(self, proc_output) -> None:
        proc_output.assertWaitFor('vpr_node: error: base_checkpoint', timeout=60)


@launch_testing.post_shutdown_test()
class TestExit:
    """The node exits with code 2 on a bad set-up."""

    def test_exit_code(self, proc_info) -> None:
        launch_testing.asserts.assertExitCodes(proc_info, allowable_exit_codes=[2])
