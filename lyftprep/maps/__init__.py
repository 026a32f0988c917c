"""The semantic map: Lyft ``semantic_map.pb`` (road-network protobuf) → vector map → global raster → crops."""
