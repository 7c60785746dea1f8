<annotation>
  <filename>s0051_y420_x0720.png</filename>
  <size>
    <width>300</width>
    <height>300</height>
    <depth>3</depth>
  </size>
</annotation>
