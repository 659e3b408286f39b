"""ai2thor.platform's names, for the sidecar's --platform."""


class CloudRendering:
    pass
