"""The microscope camera as a service: frames at the camera's rate and a JPEG preview for the UI."""
