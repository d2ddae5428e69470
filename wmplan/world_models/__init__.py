"""World models over token sequences; `maskgit` holds the shared masked-token machinery."""
