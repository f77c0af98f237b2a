<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS profile that keeps every socket of a participant on the loopback interface.
     ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST limits who is discovered, but Fast DDS still binds its
     unicast ports on 0.0.0.0; with this profile they bind 127.0.0.1 only.
     Use: FASTRTPS_DEFAULT_PROFILES_FILE=/path/fastdds_loopback.xml policy_node ... -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>loopback_udp</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="loopback_only" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>loopback_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
