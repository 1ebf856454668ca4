<?xml version="1.0" encoding="UTF-8"?>
<connections>
    <connection from="R0M1" to="M1M2" fromLane="0" toLane="0"/>
    <connection from="M0M1" to="M1M2" fromLane="0" toLane="1"/>
    <connection from="M0M1" to="M1M2" fromLane="1" toLane="2"/>
    <!-- The acceleration lane continues (pass: it does not wait); the motorway's right lane
         ends there and merges into it, giving way. -->
    <connection from="M1M2" to="M2M3" fromLane="0" toLane="0" pass="true"/>
    <connection from="M1M2" to="M2M3" fromLane="1" toLane="0"/>
    <connection from="M1M2" to="M2M3" fromLane="2" toLane="1"/>
</connections>
