"""The wire vocabulary: pydantic messages (`messages`), key expressions (`keys`), the registry from key
to model and the codec (`registry`), and the generated JSON Schema / AsyncAPI documents (`docs`)."""
