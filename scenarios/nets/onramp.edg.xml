<?xml version="1.0" encoding="UTF-8"?>
<edges>
    <edge id="M0M1" from="M0" to="M1" numLanes="2" speed="27.78" priority="5"/>
    <edge id="M1M2" from="M1" to="M2" numLanes="3" speed="27.78" priority="5"/>
    <edge id="M2M3" from="M2" to="M3" numLanes="2" speed="27.78" priority="5"/>
    <edge id="M3M2" from="M3" to="M2" numLanes="2" speed="27.78" priority="5"/>
    <edge id="M2M1" from="M2" to="M1" numLanes="2" speed="27.78" priority="5"/>
    <edge id="M1M0" from="M1" to="M0" numLanes="2" speed="27.78" priority="5"/>
    <edge id="R0M1" from="R0" to="M1" numLanes="1" speed="22.22" priority="2" shape="250,-160 500,-60 700,-11"/>
</edges>
