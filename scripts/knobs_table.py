"""Print the knobs of ``config["transfusor"]`` as the README's markdown table (key, default, meaning).

Usage: python scripts/knobs_table.py
The table is generated from the fields of transfusor_env.envs.settings.TransfusorSettings.
"""

from transfusor_env.envs.settings import knobs_table

if __name__ == "__main__":
    print(knobs_table())
