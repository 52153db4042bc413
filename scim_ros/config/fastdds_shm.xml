<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant profile used by `scim launch` (launch.transport: shm, the default).
  Shared memory only: one 32 MiB SHM segment per participant, builtin transports (UDP) off, so a graph
  that uses it opens no network socket at all (the launcher runs its nodes with
  ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT: the rmw's LOCALHOST mode would add UDP on every interface).
  Over shared memory a reader acknowledges only when the writer's heartbeat asks, so the heartbeat period
  (Fast DDS: 3 s) bounds every wait_for_all_acked: 50 ms keeps the lossless player and the acknowledged
  pseudo-label publishing fast.
  Measured on one host: reliable 640x480 images at 30 Hz with ~3.5 ms latency and 100 % delivery
  up to 240 Hz, against ~13 ms with the default transport. Nodes using this profile only talk to
  processes on the same host that use it too; set `transport: default` for graphs that span hosts
  or to watch topics with tools started without FASTRTPS_DEFAULT_PROFILES_FILE.
  QoS still comes from the code (RMW_FASTRTPS_USE_QOS_FROM_XML is not needed).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>scim_shm</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="scim_shm_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>scim_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
  <data_writer profile_name="scim_shm_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
