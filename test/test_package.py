"""package.xml stays a valid manifest that agrees with the Python package.

What colcon installs where (executables in lib/dad_ros, the ament marker, params, launch) is
checked by building it for real in test_colcon.py, not by searching setup.py's text.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import dad_ros

ROOT = Path(__file__).resolve().parents[1]
REQUIRED_EXEC = {'rclpy', 'sensor_msgs', 'std_msgs', 'geometry_msgs', 'nav_msgs',
                 'visualization_msgs', 'diagnostic_msgs', 'std_srvs'}


def manifest() -> ET.Element:
    return ET.parse(ROOT / 'package.xml').getroot()


def test_package_xml_is_format_3_ament_python_with_the_runtime_dependencies() -> None:
    root = manifest()
    assert root.tag == 'package' and root.get('format') == '3'
    assert root.findtext('name') == 'dad_ros'
    assert root.findtext('export/build_type') == 'ament_python'
    exec_depends = {e.text for e in root.findall('exec_depend')}
    assert REQUIRED_EXEC <= exec_depends, REQUIRED_EXEC - exec_depends
    for tag in ('description', 'maintainer', 'license'):
        assert (root.findtext(tag) or '').strip(), tag


def test_versions_agree() -> None:
    setup_py = (ROOT / 'setup.py').read_text(encoding='utf-8')
    match = re.search(r"version='([^']+)'", setup_py)
    assert match is not None
    assert manifest().findtext('version') == match.group(1) == dad_ros.__version__


def test_install_pins_torch_before_the_package() -> None:
    """torch comes from the lock and goes first: an unpinned torch pulls a CUDA build."""
    makefile = (ROOT / 'Makefile').read_text(encoding='utf-8')
    lock = (ROOT / 'requirements' / 'lock.txt').read_text(encoding='utf-8').splitlines()
    assert 'torch==2.13.0' in lock
    install = makefile[makefile.index('$(STAMP):'):]
    install = install[:install.index('touch $(STAMP)')]
    assert install.index('-c $(LOCK) torch') < install.index("-c $(LOCK) -e '.[$(EXTRAS)]'")
    assert re.search(r'^EXTRAS := .*\bros\b.*\bdev\b', makefile, re.M), 'EXTRAS: ros, dev'
    # every pip install of the venv is constrained by the lock
    pip_lines = [ln for ln in install.splitlines() if 'pip install' in ln]
    assert pip_lines and all('-c $(LOCK)' in ln for ln in pip_lines), pip_lines
