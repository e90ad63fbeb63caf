"""The paper's claims in its own words, the titles the report gives them, and their keys."""

TITLE_TRANSFORMER = "Transformer scores the highest median on every env under partial observability"
TITLE_MLP_FULL = "MLP frequently achieves the highest returns under full observability"
TITLE_CHEETAH = "Transformer is strongest on HalfCheetah under full observability"
TITLE_ALL_LOSE = "Every encoder loses return under partial observability"
TITLE_UNITS = "UniTS underperforms across all settings"
TITLE_MLP_DROP = "MLP has the largest drop under partial observability on average"
TITLE_TAILS = "Latent-memory models (GRU, LRU, GTrXL) have heavier low-return tails under partial observability"
TITLE_TAILS_P10 = TITLE_TAILS + ", by absolute P10"
TITLE_TAILS_RATIO = TITLE_TAILS + ", by P10 / median"
TITLE_ANT = "Ant is the hardest env under partial observability"
TITLES = (TITLE_TRANSFORMER, TITLE_MLP_FULL, TITLE_CHEETAH, TITLE_ALL_LOSE, TITLE_UNITS, TITLE_MLP_DROP,
          TITLE_TAILS_P10, TITLE_TAILS_RATIO, TITLE_ANT)
# The claims' keys: what an analysis plan (sensorppo.analysis.plan) names them by.
KEY_TRANSFORMER, KEY_MLP_FULL, KEY_CHEETAH, KEY_ALL_LOSE, KEY_UNITS = (
    "transformer-best", "mlp-best-full", "transformer-best-cheetah", "all-lose", "units-under")
KEY_MLP_DROP, KEY_TAILS_P10, KEY_TAILS_RATIO, KEY_ANT = "mlp-drop", "tails-p10", "tails-ratio", "ant-hardest"

QUOTE_TRANSFORMER = ("The Transformer policy, on the other hand, proves to be the most robust of all models "
                     "under partial observability, scoring the highest evaluation medians across all "
                     "environments and maintaining relatively stable performance.")
QUOTE_MLP_FULL = ("The MLP frequently achieves the highest returns under full observability, benefiting "
                  "from its architectural simplicity and straightforward feature transformations.")
QUOTE_CHEETAH = ("On HalfCheetah, multiple sequence models are competitive: the Transformer achieves the "
                 "strongest performance, and simpler recurrent models like the GRU and LRU also perform "
                 "well")
QUOTE_ALL_LOSE = ("Under the partial observability induced by the sensor failure model, all agents exhibit "
                  "reduced performance relative to the fully observed setting")
QUOTE_UNITS = "A notable exception among the sequence models is UniTS, which underperforms across all settings."
QUOTE_MLP_DROP = ("Without temporal context, the MLP experiences the most significant drops in performance "
                  "on average, particularly in Hopper and Walker2d")
QUOTE_TAILS = ("Agents that rely on memory primarily through latent recurrence -- whether implemented via "
               "RNNs, state space dynamics, or the gated recurrent attention mechanisms seen in GTrXL -- "
               "also demonstrate a substantial lack of robustness. In very few settings, these latent-memory "
               "models do outperform the MLP by a small margin, [...] but more often they exhibit noticeably "
               "heavier low-return tails.")
QUOTE_ANT = ("Of the tasks evaluated, Ant proves comparatively challenging under partial observability, and "
             "most sequence-based agents do not consistently translate memory over the high-dimensional "
             "state into improved returns.")
