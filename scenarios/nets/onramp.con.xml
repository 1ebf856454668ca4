<?xml version="1.0" encoding="UTF-8"?>
<connections>
    <connection from="R0M1" to="M1M2" fromLane="0" toLane="0"/>
    <connection from="M0M1" to="M1M2" fromLane="0" toLane="1"/>
    <connection from="M0M1" to="M1M2" fromLane="1" toLane="2"/>
    <connection from="M1M2" to="M2M3" fromLane="0" toLane="0"/>
    <connection from="M1M2" to="M2M3" fromLane="1" toLane="0"/>
    <connection from="M1M2" to="M2M3" fromLane="2" toLane="1"/>
</connections>
