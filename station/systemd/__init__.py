"""systemd unit and udev rules shipped with the station, installed by ``station install-service``."""
