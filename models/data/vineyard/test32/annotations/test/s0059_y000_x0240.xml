<annotation>
  <filename>s0059_y000_x0240.png</filename>
  <size>
    <width>300</width>
    <height>300</height>
    <depth>3</depth>
  </size>
</annotation>
