<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS (2.x, ROS 2 Jazzy) profile for camera images between processes of one machine:
  a shared-memory segment large enough for several 640x480 RGB + depth pairs (the default
  segment, 512 KiB, holds less than one 921,600-byte RGB image, and a sample that does not fit
  overwrites the buffers of the one before), and UDP kept for discovery and other hosts with
  4 MiB socket buffers (Linux caps them at net.core.rmem_max / wmem_max).

  Use: export FASTRTPS_DEFAULT_PROFILES_FILE=/path/to/fastdds_large_images.xml in the camera
  driver's and the node's environment (both ends: the segment belongs to the sender). See
  docs/node.md, "Performance and DDS", for the measured effect.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>dad_ros_shm</transport_id>
        <type>SHM</type>
        <segment_size>16777216</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>dad_ros_udp</transport_id>
        <type>UDPv4</type>
        <sendBufferSize>4194304</sendBufferSize>
        <receiveBufferSize>4194304</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="dad_ros_large_images" is_default_profile="true">
      <rtps>
        <useBuiltinTransports>false</useBuiltinTransports>
        <userTransports>
          <transport_id>dad_ros_shm</transport_id>
          <transport_id>dad_ros_udp</transport_id>
        </userTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
