<?xml version="1.0" encoding="UTF-8"?>
<edges>
    <edge id="AB" from="A" to="B" numLanes="1" speed="22.22" priority="3"/>
    <edge id="BC" from="B" to="C" numLanes="1" speed="22.22" priority="3" shape="400.0,0.0 417.4,1.5 434.2,6.0 450.0,13.4 464.3,23.4 476.6,35.7 486.6,50.0 494.0,65.8 498.5,82.6 500.0,100.0"/>
    <edge id="CD" from="C" to="D" numLanes="1" speed="22.22" priority="3"/>
    <edge id="DC" from="D" to="C" numLanes="1" speed="22.22" priority="3"/>
    <edge id="CB" from="C" to="B" numLanes="1" speed="22.22" priority="3" shape="500.0,100.0 498.5,82.6 494.0,65.8 486.6,50.0 476.6,35.7 464.3,23.4 450.0,13.4 434.2,6.0 417.4,1.5 400.0,0.0"/>
    <edge id="BA" from="B" to="A" numLanes="1" speed="22.22" priority="3"/>
</edges>
