<?xml version="1.0" encoding="UTF-8"?>
<!-- A 2.4 km dual three-lane motorway with one gentle bend. -->
<nodes>
    <node id="A" x="0" y="0" type="priority"/>
    <node id="B" x="1200" y="0" type="priority"/>
    <node id="C" x="2350" y="300" type="priority"/>
</nodes>
