<?xml version="1.0" encoding="UTF-8"?>
<edges>
    <edge id="AB" from="A" to="B" numLanes="3" speed="33.33" priority="5"/>
    <edge id="BA" from="B" to="A" numLanes="3" speed="33.33" priority="5"/>
    <edge id="BC" from="B" to="C" numLanes="3" speed="33.33" priority="5" shape="1200,0 1600,30 2000,130 2350,300"/>
    <edge id="CB" from="C" to="B" numLanes="3" speed="33.33" priority="5" shape="2350,300 2000,130 1600,30 1200,0"/>
</edges>
