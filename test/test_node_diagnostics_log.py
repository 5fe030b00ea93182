"""The /diagnostics listener scripts use to follow vpr_node: parsing, filtering, the CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time

import pytest
from node_support import ROOT, new_domain_id, ros_context, ros_env, spinning, wait_for

pytestmark = pytest.mark.ros


def test_values_parse_back_into_what_the_node_formatted() -> None:
    from dad_ros.ros.diagnostics_log import parse_value

    assert parse_value('357') == 357 and type(parse_value('357')) is int
    assert parse_value('26.13') == pytest.approx(26.13)
    assert parse_value('1e+03') == 1000.0
    assert parse_value('False') is False and parse_value('true') is True
    assert parse_value('nan') is None  # JSON has no NaN
    assert parse_value('cpu') == 'cpu' and parse_value('') == ''
    assert parse_value('on') == 'on'


def _publish(node, messages, status_name: str, values: dict) -> None:
    from dad_ros.ros.messages import diagnostics_message

    messages.publish(diagnostics_message(node.get_clock().now().to_msg(), status_name, 1,
                                         'bad messages or dropped keyframes', values))


def test_the_latest_status_of_the_node_is_kept(tmp_path) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node

    from dad_ros.ros.diagnostics_log import DiagnosticsLog, read_status

    out = tmp_path / 'diag.json'
    assert read_status(out) is None
    with ros_context() as context:
        listener = DiagnosticsLog('/vpr_node', out, context=context)
        talker = Node('talker', context=context)
        pub = talker.create_publisher(DiagnosticArray, '/diagnostics', 10)
        with spinning(context, listener, talker):
            assert wait_for(lambda: pub.get_subscription_count() > 0, 10.0)
            for k in (1, 2, 3):
                _publish(talker, pub, 'vpr_node: place recognition',
                         {'keyframes': k, 'worker_busy': k < 3, 'latency_ms': 12.5 * k,
                          'last_score': math.nan, 'verification': 'on'})
                time.sleep(0.05)
            _publish(talker, pub, 'other_vpr_node: place recognition', {'keyframes': 99})
            assert wait_for(lambda: (read_status(out) or {}).get('messages') == 3, 10.0)
            time.sleep(0.3)  # the other node's status arrives and must change nothing
        listener.destroy_node()
        talker.destroy_node()
    record = read_status(out)
    assert record is not None and record['messages'] == listener.messages == 3
    assert record['name'] == 'vpr_node: place recognition' and record['level'] == 1
    assert record['values'] == {'keyframes': 3, 'worker_busy': False, 'latency_ms': 37.5,
                                'last_score': None, 'verification': 'on'}


def test_the_command_keeps_the_status_until_it_is_stopped(tmp_path) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node

    from dad_ros.ros.diagnostics_log import read_status

    domain = new_domain_id()
    out = tmp_path / 'sub' / 'diag.json'
    proc = subprocess.Popen([sys.executable, '-m', 'dad_ros.ros.diagnostics_log', '--out',
                             str(out), '--duration', '20'], env=ros_env(domain), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        with ros_context(domain) as context:
            talker = Node('talker', context=context)
            pub = talker.create_publisher(DiagnosticArray, '/diagnostics', 10)
            assert wait_for(lambda: pub.get_subscription_count() > 0, 20.0)
            def published() -> bool:  # repeated, as the node does: the first may beat discovery
                _publish(talker, pub, 'vpr_node: place recognition', {'keyframes': 7})
                return out.is_file()

            assert wait_for(published, 10.0, 0.2)
            talker.destroy_node()
    finally:
        proc.terminate()
        output, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, output
    record = read_status(out)
    assert record is not None and record['values'] == {'keyframes': 7}
    assert json.loads(output.strip().splitlines()[-1])['statuses'] >= 1


def test_the_command_stops_by_itself_after_its_duration(tmp_path) -> None:
    out = tmp_path / 'diag.json'
    start = time.monotonic()
    done = subprocess.run([sys.executable, '-m', 'dad_ros.ros.diagnostics_log', '--out',
                           str(out), '--duration', '2'], env=ros_env(new_domain_id()), cwd=ROOT,
                          capture_output=True, text=True, timeout=30, check=False)
    took = time.monotonic() - start
    assert done.returncode == 0, done.stderr
    assert 2.0 <= took < 25.0  # the listener's own start-up (rclpy import) counts too
    assert json.loads(done.stdout.strip().splitlines()[-1]) == {'statuses': 0}
    assert not out.exists()  # nothing heard, nothing written
