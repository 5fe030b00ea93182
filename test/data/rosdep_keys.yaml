# rosdep keys dad_ros/package.xml may use, pinned from ros/rosdistro@8468e88ccd523427f9131e39d2af0938f1c298b2 (2026-08-22).
# system_keys: the entries of rosdep/python.yaml, verbatim (the rules rosdep resolves);
# ros_packages: package -> release repository in jazzy/distribution.yaml.
# A key missing here is a key `rosdep install` cannot resolve (test/test_rosdep_keys.py).
# Refresh: copy the entries again from that repository; never invent a key.
source: ros/rosdistro@8468e88ccd523427f9131e39d2af0938f1c298b2
ros_packages: {ament_index_python: ament_index, builtin_interfaces: rcl_interfaces,
  diagnostic_msgs: common_interfaces, lifecycle_msgs: rcl_interfaces,
  geometry_msgs: common_interfaces, launch: launch, launch_ros: launch_ros, nav_msgs: common_interfaces,
  rclpy: rclpy, rosgraph_msgs: rcl_interfaces, sensor_msgs: common_interfaces, std_msgs: common_interfaces,
  std_srvs: common_interfaces, tf2_msgs: geometry2, tf2_ros: geometry2, visualization_msgs: common_interfaces}
system_keys:
  python3-faiss:
    '*':
      pip: [faiss-cpu]
    debian:
      '*': [python3-faiss]
      bookworm:
        pip: [faiss-cpu]
    ubuntu:
      '*': [python3-faiss]
      focal:
        pip: [faiss-cpu]
      noble:
        pip: [faiss-cpu]
  python3-hypothesis:
    debian: [python3-hypothesis]
    fedora: [python3-hypothesis]
    gentoo: [dev-python/hypothesis]
    ubuntu: [python3-hypothesis]
  python3-matplotlib:
    alpine: [py3-matplotlib]
    arch: [python-matplotlib]
    debian: [python3-matplotlib]
    fedora: [python3-matplotlib]
    freebsd: [math/py-matplotlib]
    gentoo: [dev-python/matplotlib]
    nixos: [python3Packages.matplotlib]
    openembedded: [python3-matplotlib@meta-python]
    opensuse: [python3-matplotlib]
    osx:
      pip:
        depends: [pkg-config, freetype, libpng12-dev]
        packages: [matplotlib]
    rhel:
      '*': ['python%{python3_pkgversion}-matplotlib']
      '7': null
    slackware: [python3-matplotlib]
    ubuntu: [python3-matplotlib]
  python3-numpy:
    alpine: [py3-numpy]
    arch: [python-numpy]
    debian: [python3-numpy]
    fedora: [python3-numpy]
    freebsd: [math/py-numpy]
    gentoo: [dev-python/numpy]
    nixos: [python3Packages.numpy]
    openembedded: [python3-numpy@openembedded-core]
    opensuse: [python3-numpy]
    rhel: ['python%{python3_pkgversion}-numpy']
    ubuntu: [python3-numpy]
  python3-opencv:
    debian: [python3-opencv]
    fedora: [python3-opencv]
    gentoo: ['media-libs/opencv[python]']
    nixos: [python3Packages.opencv4]
    openembedded: [opencv@meta-oe]
    opensuse: [python3-opencv]
    rhel:
      '*': [python3-opencv]
      '7': null
      '8': null
    ubuntu: [python3-opencv]
  python3-pil:
    alpine: [py3-pillow]
    arch: [python-pillow]
    debian: [python3-pil]
    fedora: [python3-pillow, python3-pillow-qt]
    freebsd: [graphics/py-pillow]
    gentoo: [dev-python/pillow]
    nixos: [python3Packages.pillow]
    openembedded: [python3-pillow@meta-python]
    opensuse: [python3-Pillow]
    osx:
      pip:
        packages: [Pillow]
    rhel: [python3-pillow]
    slackware:
      slackpkg:
        packages: [python3-pillow]
    ubuntu: [python3-pil]
  python3-pytest:
    alpine: [py3-pytest]
    arch: [python-pytest]
    debian: [python3-pytest]
    fedora: [python3-pytest]
    freebsd: [devel/py-pytest]
    gentoo: [dev-python/pytest]
    nixos: [python3Packages.pytest]
    openembedded: [python3-pytest@openembedded-core]
    opensuse: [python3-pytest]
    osx:
      pip:
        packages: [pytest]
    rhel: ['python%{python3_pkgversion}-pytest']
    ubuntu: [python3-pytest]
  python3-rosbags-pip:
    debian:
      pip:
        packages: [rosbags]
    osx:
      pip:
        packages: [rosbags]
    ubuntu:
      pip:
        packages: [rosbags]
  python3-torch:
    arch: [python-pytorch]
    debian: [python3-torch]
    gentoo: [pytorch]
    nixos: [python3Packages.torch]
    opensuse: [python3-torch]
    osx: [pytorch]
    ubuntu:
      '*': [python3-torch]
      bionic: null
      focal: null
  python3-tqdm:
    alpine: [py3-tqdm]
    debian: [python3-tqdm]
    fedora: [python3-tqdm]
    nixos: [python3Packages.tqdm]
    openembedded: [python3-tqdm@meta-python]
    osx:
      pip:
        packages: [tqdm]
    rhel: [python3-tqdm]
    ubuntu:
      '*': [python3-tqdm]
  python3-yaml:
    alpine: [py3-yaml]
    arch: [python-yaml]
    debian: [python3-yaml]
    fedora: [python3-PyYAML]
    freebsd: [devel/py-pyyaml]
    gentoo: [dev-python/pyyaml]
    nixos: [python3Packages.pyyaml]
    openembedded: [python3-pyyaml@openembedded-core]
    opensuse: [python3-PyYAML]
    osx:
      pip:
        packages: [pyyaml]
    rhel: ['python%{python3_pkgversion}-yaml']
    ubuntu: [python3-yaml]

