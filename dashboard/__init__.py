"""The Streamlit dashboard: a thin presentation layer over xrl_core."""
