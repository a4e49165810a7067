<?xml version="1.0" encoding="UTF-8" ?>
<!-- The Fast DDS profile the affordance node gives itself (its main() sets
     FASTRTPS_DEFAULT_PROFILES_FILE to this file unless the user has chosen a profile).

     With Fast DDS's defaults a publisher on the same host sends a camera frame through its
     own 512 KiB shared-memory segment; a 640x480 rgb8 frame (900 KiB) does not fit, its
     fragments overwrite each other there, and a best-effort reader loses the frame. What
     the reader can change: its readers announce only UDP locators (defaultUnicastLocatorList),
     so every publisher sends them frames over UDP, into a receive buffer that holds several
     frames (the kernel caps it at net.core.rmem_max). Its own outputs (1.2 MB heatmaps) go to
     local readers through a 16 MiB shared-memory segment of its own.

     Any other process may use it too; a camera driver needs it for nothing. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large_frames</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp_large_frames</transport_id>
      <type>UDPv4</type>
      <receiveBufferSize>16777216</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="large_frames" is_default_profile="true">
    <rtps>
      <defaultUnicastLocatorList>
        <locator>
          <udpv4/>
        </locator>
      </defaultUnicastLocatorList>
      <userTransports>
        <transport_id>shm_large_frames</transport_id>
        <transport_id>udp_large_frames</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
