"""What a drone's camera gives: exposure from its height, photos and their footprints."""
