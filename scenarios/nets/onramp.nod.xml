<?xml version="1.0" encoding="UTF-8"?>
<!-- Two-lane motorway with an on-ramp, a 300 m acceleration lane and a lane drop. -->
<nodes>
    <node id="M0" x="0" y="0" type="priority"/>
    <node id="M1" x="700" y="0" type="priority"/>
    <node id="M2" x="1000" y="0" type="priority"/>
    <node id="M3" x="1800" y="0" type="priority"/>
    <node id="R0" x="250" y="-160" type="priority"/>
</nodes>
