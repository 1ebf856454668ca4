<?xml version="1.0" encoding="UTF-8"?>
<!-- Four-arm intersection without signals: E-W is the major road, N-S the minor one. -->
<nodes>
    <node id="C" x="0" y="0" type="priority"/>
    <node id="N" x="0" y="250" type="priority"/>
    <node id="S" x="0" y="-250" type="priority"/>
    <node id="E" x="300" y="0" type="priority"/>
    <node id="W" x="-300" y="0" type="priority"/>
</nodes>
