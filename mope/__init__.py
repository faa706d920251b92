"""mope: Mixture of Progressive Experts for continual adaptation in autonomous driving."""

__version__ = "0.1.0"
