<annotation>
  <filename>s0051_y000_x0980.png</filename>
  <size>
    <width>300</width>
    <height>300</height>
    <depth>3</depth>
  </size>
</annotation>
