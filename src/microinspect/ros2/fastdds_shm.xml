<?xml version="1.0" encoding="UTF-8" ?>
<!-- microinspect's Fast DDS profile: shared memory with a 32 MiB segment, so that camera images (2.7 MB at
     1280x720 RGB) between processes on one machine go through shared memory instead of fragmented UDP, which
     drops them under best-effort QoS. UDP stays for discovery and for other machines. Reliable writers ask
     for acknowledgements every 0.1 s instead of Fast DDS's 3 s, so that a node's last step and status records,
     which it waits for its subscribers to acknowledge before it exits, are acknowledged at once. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>microinspect_shm</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="microinspect_shm_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>microinspect_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>true</useBuiltinTransports>
    </rtps>
  </participant>
  <data_writer profile_name="microinspect_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
