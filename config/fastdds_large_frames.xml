<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for camera-sized frames on one host: the default shared-memory segment
     (512 KiB) is smaller than one 640x480 rgb8 frame (900 KiB), so such frames travel as UDP
     fragments and best-effort readers lose most of them under CPU load. A 16 MiB segment
     carries them whole. Use: FASTRTPS_DEFAULT_PROFILES_FILE=<this file> for every process. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large_frames</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="large_frames" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_large_frames</transport_id>
        <transport_id>udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
